/* Host test of the MCU receiver: reads a byte stream as hex from stdin (whitespace ignored),
 * feeds it byte by byte and prints one line per event:
 *   T seq t_ms count {track class conf x y z range sigma method flags}
 *   H seq t_ms status fps_x10 latency_ms dropped
 *   E code
 * tests/edge/protocol/test_mcu_decoder.py builds and runs it against Python-encoded vectors. */
#include <stdio.h>
#include <ctype.h>
#include "edgerange_proto.h"

static int hexval(int c) { return isdigit(c) ? c - '0' : tolower(c) - 'a' + 10; }

int main(void)
{
    er_rx_t rx;
    er_packet_t pkt;
    int c, hi = -1;
    er_rx_init(&rx);
    while ((c = getchar()) != EOF) {
        if (!isxdigit(c))
            continue;
        if (hi < 0) {
            hi = hexval(c);
            continue;
        }
        uint8_t byte = (uint8_t)(hi * 16 + hexval(c));
        hi = -1;
        int r = er_rx_feed(&rx, byte, &pkt);
        if (r == ER_PACKET && pkt.type == ER_TYPE_TARGETS) {
            printf("T %u %lu %u", pkt.seq, (unsigned long)pkt.t_ms, pkt.count);
            for (int k = 0; k < pkt.count; k++) {
                const er_target_t *t = &pkt.targets[k];
                printf(" %u %u %u %d %d %d %u %u %u %u", t->track_id, t->class_id, t->confidence,
                       t->x_mm, t->y_mm, t->z_mm, t->range_mm, t->sigma_mm, t->method, t->flags);
            }
            printf("\n");
        } else if (r == ER_PACKET) {
            printf("H %u %lu %u %u %u %u\n", pkt.seq, (unsigned long)pkt.t_ms, pkt.status,
                   pkt.fps_x10, pkt.latency_ms, pkt.dropped_frames);
        } else if (r < 0) {
            printf("E %d\n", r);
        }
    }
    printf("# packets=%lu errors=%lu\n", (unsigned long)rx.packets, (unsigned long)rx.errors);
    return 0;
}
