/* edgerange binary wire format: a receiver for the MCU side (C99, no malloc, no stdio).
 *
 * Feed every received byte to er_rx_feed(); when it returns ER_PACKET the packet is in *out.
 * Packets are COBS(body) + 0x00; the body is little-endian. Version 2 (what edgerange sends by
 * default):
 *   u8 version=2, u8 type (1 TARGETS, 2 HEARTBEAT), u16 seq, u32 t_ms, u16 body_len,
 *   payload, u32 CRC-32C (Castagnoli) of every body byte before it
 * Version 1 (link.wire_version: 1):
 *   u8 version=1, u8 type, u16 seq, u32 t_ms, payload, u16 CRC-16/CCITT-FALSE
 * Both are decoded (define ER_ACCEPT_V1 0 to refuse v1, whose CRC-16 is the weaker check).
 * See docs/protocol.md. A range_mm of 0xFFFF means the target has no position: ignore x/y/z.
 *
 * The receiver COBS-decodes and checks the CRC as bytes arrive: it holds one decoded body of at
 * most ER_BODY_MAX bytes, and nothing else. *out is written only when a packet is accepted.
 */
#ifndef EDGERANGE_PROTO_H
#define EDGERANGE_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifndef ER_MAX_TARGETS
#define ER_MAX_TARGETS 8 /* records kept per packet; larger packets are rejected (ER_ERR_TOO_MANY) */
#endif
#if ER_MAX_TARGETS < 0 || ER_MAX_TARGETS > 255
#error "ER_MAX_TARGETS must be 0..255 (a packet holds at most 255 records)"
#endif
#ifndef ER_ACCEPT_V1
#define ER_ACCEPT_V1 1
#endif
#define ER_BODY_MAX (10 + 1 + 16 * ER_MAX_TARGETS + 4) /* the largest body kept (v2) */
/* Frames longer than this (COBS bytes, the sender's largest plus margin) are dropped as overflows. */
#define ER_FRAME_MAX 4200

#define ER_TYPE_TARGETS 1
#define ER_TYPE_HEARTBEAT 2
#define ER_UNKNOWN 0xFFFFu
/* the record's method field: the ranging method that produced the position */
#define ER_METHOD_NONE 0
#define ER_METHOD_KNOWN_SIZE 1
#define ER_METHOD_GROUND_PLANE 2
#define ER_METHOD_ROW_CURVE 3
#define ER_METHOD_STEREO 4
#define ER_METHOD_DEPTH_MAP 5
#define ER_METHOD_PNP 6
#define ER_METHOD_FUSED 7
#define ER_FLAG_CLAMPED 0x01
#define ER_FLAG_PREDICTED 0x02
#define ER_FLAG_METHODS_DISAGREE 0x04 /* fused methods disagreed: the most reliable kept, sigma widened */
#define ER_STATUS_CAMERA_OK 0x0001
#define ER_STATUS_DETECTOR_OK 0x0002
#define ER_STATUS_LINK_OK 0x0004
#define ER_STATUS_RANGING_CALIBRATED 0x0008

enum er_result {
    ER_NONE = 0,          /* byte consumed, no packet yet */
    ER_PACKET = 1,        /* a packet was decoded into *out */
    ER_ERR_COBS = -1,     /* a COBS block runs past the end of the frame (or a zero inside it) */
    ER_ERR_CRC = -2,
    ER_ERR_VERSION = -3,
    ER_ERR_TYPE = -4,
    ER_ERR_LENGTH = -5,   /* body shorter than its header, v2 length field wrong, payload size wrong */
    ER_ERR_TOO_MANY = -6, /* a valid packet with more records than ER_MAX_TARGETS */
    ER_ERR_OVERFLOW = -7  /* frame longer than ER_FRAME_MAX */
};

typedef struct {
    uint16_t track_id;  /* 0 = untracked */
    uint8_t class_id;
    uint8_t confidence; /* conf * 255 */
    int16_t x_mm, y_mm, z_mm; /* robot frame: x forward, y left, z up */
    uint16_t range_mm;  /* ER_UNKNOWN: no position */
    uint16_t sigma_mm;  /* ER_UNKNOWN: unknown */
    uint8_t method;     /* 0 none 1 known_size 2 ground_plane 3 row_curve 4 stereo 5 depth_map 6 pnp 7 fused */
    uint8_t flags;
} er_target_t;

typedef struct {
    uint8_t version;    /* 1 or 2: the wire version the packet came in */
    uint8_t type;
    uint16_t seq;
    uint32_t t_ms;
    /* TARGETS */
    uint8_t count;
    er_target_t targets[ER_MAX_TARGETS];
    /* HEARTBEAT */
    uint16_t status, fps_x10, latency_ms, dropped_frames;
} er_packet_t;

typedef struct {
    uint8_t body[ER_BODY_MAX]; /* the first ER_BODY_MAX decoded bytes of the frame */
    uint16_t body_len;         /* decoded bytes of the frame so far, kept or not */
    uint16_t frame_len;        /* received (COBS) bytes of the frame so far */
    uint8_t left;              /* data bytes left in the current COBS block */
    uint8_t code;              /* code byte of the current block, 0 before the first */
    uint8_t overflowing;       /* the frame is too long: skip to the next 0x00 */
    uint8_t tail[4];           /* the last 4 decoded bytes, not yet in the CRC */
    uint16_t crc16;
    uint32_t crc32;
    uint32_t packets, errors;
} er_rx_t;

uint16_t er_crc16(const uint8_t *data, size_t n);  /* CRC-16/CCITT-FALSE, check 0x29B1 */
uint32_t er_crc32c(const uint8_t *data, size_t n); /* CRC-32C, check 0xE3069283 */
/* Decode one COBS frame (no delimiter) into out[cap]; returns the length, or -1 if malformed. */
long er_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);
/* Decode one frame (COBS bytes without the 0x00): ER_PACKET (in *out) or an ER_ERR_*. */
int er_decode_frame(const uint8_t *frame, size_t n, er_packet_t *out);
void er_rx_init(er_rx_t *rx);
/* Feed one byte: ER_NONE, ER_PACKET (in *out) or an ER_ERR_* for a dropped frame. */
int er_rx_feed(er_rx_t *rx, uint8_t byte, er_packet_t *out);

#endif
