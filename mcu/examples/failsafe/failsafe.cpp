// See failsafe.h.
#include "failsafe.h"

static const uint16_t kNeedStatus = ER_STATUS_CAMERA_OK | ER_STATUS_DETECTOR_OK;

Failsafe::Failsafe(uint16_t timeout_ms)
    : timeout_ms_(timeout_ms), last_fresh_ms_(0), last_seq_(0), have_fresh_(false), healthy_(false)
{
    er_rx_init(&rx_);
    clear_nearest();
}

void Failsafe::clear_nearest()
{
    for (uint8_t c = 0; c < FS_CLASSES; c++)
        nearest_[c].valid = false;
}

int Failsafe::on_byte(uint8_t byte, uint32_t now_ms)
{
    int r = er_rx_feed(&rx_, byte, &pkt_);
    if (r == ER_PACKET)
        on_packet(now_ms);
    return r;
}

void Failsafe::on_packet(uint32_t now_ms)
{
    bool fresh = !have_fresh_ || pkt_.seq != last_seq_;
    last_seq_ = pkt_.seq;
    if (!fresh)
        return;
    have_fresh_ = true;
    last_fresh_ms_ = now_ms;
    if (pkt_.type == ER_TYPE_HEARTBEAT) {
        healthy_ = (pkt_.status & kNeedStatus) == kNeedStatus;
        return;
    }
    clear_nearest();
    for (uint8_t k = 0; k < pkt_.count; k++) {
        const er_target_t &t = pkt_.targets[k];
        if (t.range_mm == ER_UNKNOWN || t.class_id >= FS_CLASSES)
            continue; // no position, or a class this sketch does not track
        Nearest &n = nearest_[t.class_id];
        if (n.valid && n.range_mm <= t.range_mm)
            continue;
        n.valid = true;
        n.track_id = t.track_id;
        n.range_mm = t.range_mm;
        n.x_mm = t.x_mm;
        n.y_mm = t.y_mm;
        n.z_mm = t.z_mm;
        n.confidence = t.confidence;
    }
}

bool Failsafe::motors_enabled(uint32_t now_ms)
{
    // Unsigned subtraction: correct across the wrap of a 32-bit millisecond clock.
    bool alive = have_fresh_ && (uint32_t)(now_ms - last_fresh_ms_) < timeout_ms_;
    if (!alive) {
        clear_nearest();
        healthy_ = false; // after a silence, only a new healthy HEARTBEAT lets the motors run
    }
    return alive && healthy_;
}
