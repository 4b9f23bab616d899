/* edgerange binary wire format v1/v2 receiver; see edgerange_proto.h and docs/protocol.md.
 * Every shift is done on uint16_t/uint32_t operands, so the code is defined on 16-bit-int MCUs. */
#include "edgerange_proto.h"

static uint16_t crc16_step(uint16_t crc, uint8_t byte)
{
    crc ^= (uint16_t)((uint16_t)byte << 8);
    for (uint8_t b = 0; b < 8; b++)
        crc = (crc & 0x8000u) ? (uint16_t)((uint16_t)(crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    return crc;
}

static uint32_t crc32c_step(uint32_t crc, uint8_t byte)
{
    crc ^= byte;
    for (uint8_t b = 0; b < 8; b++)
        crc = (crc & 1u) ? (crc >> 1) ^ UINT32_C(0x82F63B78) : crc >> 1;
    return crc;
}

uint16_t er_crc16(const uint8_t *data, size_t n)
{
    uint16_t crc = 0xFFFFu;
    for (size_t i = 0; i < n; i++)
        crc = crc16_step(crc, data[i]);
    return crc;
}

uint32_t er_crc32c(const uint8_t *data, size_t n)
{
    uint32_t crc = UINT32_C(0xFFFFFFFF);
    for (size_t i = 0; i < n; i++)
        crc = crc32c_step(crc, data[i]);
    return crc ^ UINT32_C(0xFFFFFFFF);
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

static uint16_t u16(const uint8_t *p) { return (uint16_t)((uint16_t)p[0] | (uint16_t)((uint16_t)p[1] << 8)); }
static uint32_t u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static void frame_reset(er_rx_t *rx)
{
    rx->body_len = 0;
    rx->frame_len = 0;
    rx->left = 0;
    rx->code = 0;
    rx->overflowing = 0;
    rx->crc16 = 0xFFFFu;
    rx->crc32 = UINT32_C(0xFFFFFFFF);
}

/* One decoded body byte: kept while there is room; the byte leaving the 4-byte tail goes into
 * the CRC of the frame's version (the first byte), so the CRC covers everything but the last 4. */
static void body_byte(er_rx_t *rx, uint8_t byte)
{
    if (rx->body_len < ER_BODY_MAX)
        rx->body[rx->body_len] = byte;
    if (rx->body_len >= 4) {
        uint8_t old = rx->tail[0];
        if (rx->body[0] == 2)
            rx->crc32 = crc32c_step(rx->crc32, old);
        else if (rx->body[0] == 1)
            rx->crc16 = crc16_step(rx->crc16, old);
    }
    rx->tail[0] = rx->tail[1];
    rx->tail[1] = rx->tail[2];
    rx->tail[2] = rx->tail[3];
    rx->tail[3] = byte;
    rx->body_len++;
}

/* One non-zero byte of a frame: a COBS code byte or a data byte of the current block. */
static void frame_byte(er_rx_t *rx, uint8_t byte)
{
    if (rx->left == 0) {
        if (rx->code != 0 && rx->code != 0xFF)
            body_byte(rx, 0);
        rx->code = byte;
        rx->left = (uint8_t)(byte - 1);
    } else {
        body_byte(rx, byte);
        rx->left--;
    }
}

/* Checks a complete body; fills *out only when every check passes. */
static int frame_end(er_rx_t *rx, er_packet_t *out)
{
    const uint8_t *b = rx->body;
    uint16_t n = rx->body_len;
    uint16_t head, crc_len;
    if (rx->left != 0)
        return ER_ERR_COBS;
    if (n == 0)
        return ER_ERR_LENGTH;
    if (b[0] == 2) {
        head = 10;
        crc_len = 4;
    } else if (b[0] == 1 && ER_ACCEPT_V1) {
        head = 8;
        crc_len = 2;
    } else {
        return ER_ERR_VERSION;
    }
    if (n < head + crc_len)
        return ER_ERR_LENGTH;
    if (b[0] == 2) {
        if (u16(b + 8) != n)
            return ER_ERR_LENGTH;
        if ((rx->crc32 ^ UINT32_C(0xFFFFFFFF)) != u32(rx->tail))
            return ER_ERR_CRC;
    } else {
        uint16_t crc = crc16_step(crc16_step(rx->crc16, rx->tail[0]), rx->tail[1]);
        if (crc != u16(rx->tail + 2))
            return ER_ERR_CRC;
    }
    uint16_t payload = (uint16_t)(n - head - crc_len);
    const uint8_t *p = b + head;
    if (b[1] == ER_TYPE_TARGETS) {
        if (payload < 1)
            return ER_ERR_LENGTH;
        if (payload != 1u + 16u * p[0])
            return ER_ERR_LENGTH;
#if ER_MAX_TARGETS < 255
        if (p[0] > ER_MAX_TARGETS)
            return ER_ERR_TOO_MANY;
#endif
    } else if (b[1] == ER_TYPE_HEARTBEAT) {
        if (payload != 8)
            return ER_ERR_LENGTH;
    } else {
        return ER_ERR_TYPE;
    }
    out->version = b[0];
    out->type = b[1];
    out->seq = u16(b + 2);
    out->t_ms = u32(b + 4);
    if (out->type == ER_TYPE_TARGETS) {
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
    } else {
        out->count = 0;
        out->status = u16(p);
        out->fps_x10 = u16(p + 2);
        out->latency_ms = u16(p + 4);
        out->dropped_frames = u16(p + 6);
    }
    return ER_PACKET;
}

void er_rx_init(er_rx_t *rx)
{
    frame_reset(rx);
    rx->packets = 0;
    rx->errors = 0;
}

int er_rx_feed(er_rx_t *rx, uint8_t byte, er_packet_t *out)
{
    if (byte != 0) {
        if (rx->overflowing)
            return ER_NONE;
        if (rx->frame_len >= ER_FRAME_MAX) {
            frame_reset(rx);
            rx->overflowing = 1;
            rx->errors++;
            return ER_ERR_OVERFLOW;
        }
        rx->frame_len++;
        frame_byte(rx, byte);
        return ER_NONE;
    }
    if (rx->overflowing || rx->frame_len == 0) {
        frame_reset(rx); /* the end of an overflow, or an empty frame: a resync zero */
        return ER_NONE;
    }
    int r = frame_end(rx, out);
    frame_reset(rx);
    if (r == ER_PACKET)
        rx->packets++;
    else
        rx->errors++;
    return r;
}

int er_decode_frame(const uint8_t *frame, size_t n, er_packet_t *out)
{
    er_rx_t rx;
    frame_reset(&rx);
    if (n == 0)
        return ER_ERR_COBS;
    if (n > ER_FRAME_MAX)
        return ER_ERR_OVERFLOW;
    for (size_t i = 0; i < n; i++) {
        if (frame[i] == 0)
            return ER_ERR_COBS;
        frame_byte(&rx, frame[i]);
    }
    return frame_end(&rx, out);
}
