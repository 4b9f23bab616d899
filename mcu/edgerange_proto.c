/* edgerange binary wire format v1 receiver; see edgerange_proto.h and docs/protocol.md. */
#include "edgerange_proto.h"

uint16_t er_crc16(const uint8_t *data, size_t n)
{
    uint16_t crc = 0xFFFF;
    for (size_t i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (int b = 0; b < 8; b++)
            crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

long er_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap)
{
    size_t i = 0, o = 0;
    if (n == 0)
        return -1;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0 || i + code - 1 > n)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            if (in[i] == 0 || o >= cap)
                return -1;
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < n) {
            if (o >= cap)
                return -1;
            out[o++] = 0;
        }
    }
    return (long)o;
}

static uint16_t u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

int er_decode_frame(const uint8_t *frame, size_t n, er_packet_t *out)
{
    uint8_t body[ER_BODY_MAX];
    long len = er_cobs_decode(frame, n, body, sizeof body);
    if (len < 0)
        return ER_ERR_COBS;
    if (len < 10)
        return ER_ERR_LENGTH;
    if (er_crc16(body, (size_t)len - 2) != u16(body + len - 2))
        return ER_ERR_CRC;
    if (body[0] != 1)
        return ER_ERR_VERSION;
    out->type = body[1];
    out->seq = u16(body + 2);
    out->t_ms = u32(body + 4);
    const uint8_t *p = body + 8;
    size_t payload = (size_t)len - 10;
    if (out->type == ER_TYPE_TARGETS) {
        if (payload < 1)
            return ER_ERR_LENGTH;
        if (p[0] > ER_MAX_TARGETS)
            return ER_ERR_TOO_MANY;
        if (payload != 1 + 16u * p[0])
            return ER_ERR_LENGTH;
        out->count = p[0];
        for (uint8_t k = 0; k < out->count; k++) {
            const uint8_t *r = p + 1 + 16 * k;
            er_target_t *t = &out->targets[k];
            t->track_id = u16(r);
            t->class_id = r[2];
            t->confidence = r[3];
            t->x_mm = (int16_t)u16(r + 4);
            t->y_mm = (int16_t)u16(r + 6);
            t->z_mm = (int16_t)u16(r + 8);
            t->range_mm = u16(r + 10);
            t->sigma_mm = u16(r + 12);
            t->method = r[14];
            t->flags = r[15];
        }
        return ER_PACKET;
    }
    if (out->type == ER_TYPE_HEARTBEAT) {
        if (payload != 8)
            return ER_ERR_LENGTH;
        out->count = 0;
        out->status = u16(p);
        out->fps_x10 = u16(p + 2);
        out->latency_ms = u16(p + 4);
        out->dropped_frames = u16(p + 6);
        return ER_PACKET;
    }
    return ER_ERR_TYPE;
}

void er_rx_init(er_rx_t *rx)
{
    rx->len = 0;
    rx->overflowing = 0;
    rx->packets = 0;
    rx->errors = 0;
}

int er_rx_feed(er_rx_t *rx, uint8_t byte, er_packet_t *out)
{
    if (byte != 0) {
        if (rx->overflowing)
            return ER_NONE;
        if (rx->len >= ER_FRAME_MAX) {
            rx->overflowing = 1;
            rx->len = 0;
            rx->errors++;
            return ER_ERR_OVERFLOW;
        }
        rx->frame[rx->len++] = byte;
        return ER_NONE;
    }
    if (rx->overflowing) {
        rx->overflowing = 0;
        return ER_NONE;
    }
    size_t n = rx->len;
    rx->len = 0;
    if (n == 0)
        return ER_NONE; /* empty frame: a resync zero */
    int r = er_decode_frame(rx->frame, n, out);
    if (r == ER_PACKET)
        rx->packets++;
    else
        rx->errors++;
    return r;
}
