// Failsafe logic of the reference sketch: reads edgerange's binary protocol (v1 or v2) with the C
// receiver, keeps the nearest target of each class, and says whether the motors may run.
//
// The motors may run only while
//   * a fresh packet (TARGETS or HEARTBEAT) arrived less than timeout_ms ago, and
//   * the last HEARTBEAT said both camera ok and detector ok.
// "Fresh" means decoded with a valid CRC and a seq different from the previous packet's (a
// repeated packet does not keep the motors alive; a restarted sender, whose seq starts again at 0,
// does). Before the first healthy HEARTBEAT, and after every silence of timeout_ms, the motors stay
// off until a HEARTBEAT says camera and detector ok. No hardware access here: the
// sketch (sketch.cpp) calls it through the HAL (hal.h), so the same code runs on the host in tests.
#ifndef EDGERANGE_FAILSAFE_H
#define EDGERANGE_FAILSAFE_H

#include <stdint.h>

extern "C" {
#include "../../edgerange_proto.h"
}

#ifndef FS_CLASSES
#define FS_CLASSES 8 // class ids 0..FS_CLASSES-1 are tracked; others are ignored
#endif

struct Nearest {
    bool valid;         // a ranged target of this class was in the last TARGETS packet
    uint16_t track_id;
    uint16_t range_mm;
    int16_t x_mm, y_mm, z_mm;
    uint8_t confidence; // conf * 255
};

class Failsafe {
public:
    explicit Failsafe(uint16_t timeout_ms);
    // One received byte at time now_ms. Returns the receiver's result (ER_PACKET, ER_ERR_*, ER_NONE).
    int on_byte(uint8_t byte, uint32_t now_ms);
    // Whether the motors may run at now_ms; clears the nearest targets once nothing is fresh.
    bool motors_enabled(uint32_t now_ms);
    const Nearest &nearest(uint8_t class_id) const { return nearest_[class_id < FS_CLASSES ? class_id : 0]; }
    const er_packet_t &last_packet() const { return pkt_; }
    uint32_t packets() const { return rx_.packets; }
    uint32_t errors() const { return rx_.errors; }

private:
    void on_packet(uint32_t now_ms);
    void clear_nearest();

    er_rx_t rx_;
    er_packet_t pkt_;
    uint16_t timeout_ms_;
    uint32_t last_fresh_ms_;
    uint16_t last_seq_;
    bool have_fresh_;
    bool healthy_;
    Nearest nearest_[FS_CLASSES];
};

#endif
