/* Host harness of the MCU receiver, loaded with ctypes by tests/mcu_host.py (tests and
 * benchmarks/fuzz_wire.py): streams in, decoded events out, and a batch counter for fuzzing.
 * Not for the MCU: it exists to run edgerange_proto.c on the same inputs as the Python decoder. */
#include <string.h>
#include "../edgerange_proto.h"

/* Canonical fields of a packet, as int64: version, type, seq, t_ms, then count and 10 fields per
 * record (TARGETS) or status, fps_x10, latency_ms, dropped_frames (HEARTBEAT). Returns how many. */
static size_t packet_fields(const er_packet_t *p, int64_t *f)
{
    size_t i = 0;
    f[i++] = p->version;
    f[i++] = p->type;
    f[i++] = p->seq;
    f[i++] = p->t_ms;
    if (p->type == ER_TYPE_TARGETS) {
        f[i++] = p->count;
        for (uint8_t k = 0; k < p->count; k++) {
            const er_target_t *t = &p->targets[k];
            f[i++] = t->track_id;
            f[i++] = t->class_id;
            f[i++] = t->confidence;
            f[i++] = t->x_mm;
            f[i++] = t->y_mm;
            f[i++] = t->z_mm;
            f[i++] = t->range_mm;
            f[i++] = t->sigma_mm;
            f[i++] = t->method;
            f[i++] = t->flags;
        }
    } else {
        f[i++] = p->status;
        f[i++] = p->fps_x10;
        f[i++] = p->latency_ms;
        f[i++] = p->dropped_frames;
    }
    return i;
}

#define FIELDS_MAX (5 + 10 * ER_MAX_TARGETS)

/* Feeds data[n] to a fresh receiver. For each event that is not ER_NONE writes its code, then
 * for a packet the number of fields and the fields. Returns the number of int64 written, -1 if
 * out[cap] is too small. stats[0..1] get the receiver's packets and errors counters. */
long er_host_feed(const uint8_t *data, size_t n, int64_t *out, size_t cap, uint32_t *stats)
{
    er_rx_t rx;
    er_packet_t pkt;
    int64_t f[FIELDS_MAX];
    size_t o = 0;
    er_rx_init(&rx);
    memset(&pkt, 0xA5, sizeof pkt);
    for (size_t i = 0; i < n; i++) {
        int r = er_rx_feed(&rx, data[i], &pkt);
        if (r == ER_NONE)
            continue;
        if (o + 2 + FIELDS_MAX > cap)
            return -1;
        out[o++] = r;
        if (r == ER_PACKET) {
            size_t k = packet_fields(&pkt, f);
            out[o++] = (int64_t)k;
            memcpy(out + o, f, k * sizeof f[0]);
            o += k;
        }
    }
    stats[0] = rx.packets;
    stats[1] = rx.errors;
    return (long)o;
}

/* Fuzz batch: inputs[k] are frames (COBS bytes, no delimiter) of lens[k] bytes concatenated; each
 * is fed, followed by one 0x00, to a fresh receiver, and every packet it yields is compared with
 * the packet that ref[ref_n] (a good frame) decodes to, version aside. Adds to counts: [0] inputs, [1] packets
 * equal to the reference, [2] packets with changed contents, [3] inputs that yielded nothing.
 * Returns 0, or -1 if ref does not decode. */
int er_host_fuzz(const uint8_t *inputs, const uint32_t *lens, size_t k, const uint8_t *ref,
                 size_t ref_n, uint64_t *counts)
{
    er_packet_t pkt;
    er_rx_t rx;
    int64_t want[FIELDS_MAX], got[FIELDS_MAX];
    if (er_decode_frame(ref, ref_n, &pkt) != ER_PACKET)
        return -1;
    size_t want_n = packet_fields(&pkt, want);
    for (size_t j = 0; j < k; j++) {
        int yielded = 0;
        er_rx_init(&rx);
        for (uint32_t i = 0; i <= lens[j]; i++) {
            uint8_t byte = i < lens[j] ? inputs[i] : 0;
            if (er_rx_feed(&rx, byte, &pkt) != ER_PACKET)
                continue;
            yielded = 1;
            size_t got_n = packet_fields(&pkt, got);
            /* field 0, the version, is not compared: the same contents in v1 are no harm */
            if (got_n == want_n && memcmp(got + 1, want + 1, (got_n - 1) * sizeof got[0]) == 0)
                counts[1]++;
            else
                counts[2]++;
        }
        counts[0]++;
        if (!yielded)
            counts[3]++;
        inputs += lens[j];
    }
    return 0;
}

/* sizeof(er_packet_t), for a caller that hands er_host_decode_into a buffer of its own. */
size_t er_host_packet_size(void) { return sizeof(er_packet_t); }

/* er_decode_frame into the caller's bytes (size er_host_packet_size()), so a test can see
 * whether a rejected frame left them as they were. */
int er_host_decode_into(const uint8_t *frame, size_t n, uint8_t *packet_bytes)
{
    er_packet_t pkt;
    memcpy(&pkt, packet_bytes, sizeof pkt);
    int r = er_decode_frame(frame, n, &pkt);
    memcpy(packet_bytes, &pkt, sizeof pkt);
    return r;
}
