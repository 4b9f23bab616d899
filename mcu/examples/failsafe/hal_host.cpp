// HAL of the sketch on a PC, for the tests: replays a recorded stream on a simulated clock.
//
// stdin: lines "T_MS HEX" (the bytes HEX arrive at millisecond T_MS; lines in time order) and a
// last line "END T_MS". The clock runs from 0 to END in steps of 1 ms; at each step the bytes due
// are made readable and loop() runs once. stdout, one line per event:
//   T_MS MOTOR 0|1                         the motor-enable line changed
//   T_MS T seq t_ms count {10 fields}      a TARGETS packet was accepted (fields as in test_decoder.c)
//   T_MS H seq t_ms status fps_x10 latency_ms dropped
//   T_MS NEAREST class track range_mm     after each TARGETS, every class with a ranged target
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "failsafe.h"
#include "hal.h"

void setup();
void loop();
const Nearest &sketch_nearest(uint8_t class_id);

static uint32_t now_ms;
static uint8_t *pending; // bytes readable now
static size_t pending_len, pending_pos, pending_cap;
static int motor = -1;

void hal_init() {}
uint32_t hal_millis() { return now_ms; }

int hal_serial_read()
{
    if (pending_pos >= pending_len)
        return -1;
    return pending[pending_pos++];
}

void hal_motor_enable(bool on)
{
    if ((int)on != motor) {
        motor = on;
        printf("%lu MOTOR %d\n", (unsigned long)now_ms, motor);
    }
}

void hal_packet(const er_packet_t &p)
{
    if (p.type == ER_TYPE_TARGETS) {
        printf("%lu T %u %lu %u", (unsigned long)now_ms, p.seq, (unsigned long)p.t_ms, p.count);
        for (int k = 0; k < p.count; k++) {
            const er_target_t &t = p.targets[k];
            printf(" %u %u %u %d %d %d %u %u %u %u", t.track_id, t.class_id, t.confidence, t.x_mm, t.y_mm,
                   t.z_mm, t.range_mm, t.sigma_mm, t.method, t.flags);
        }
        printf("\n");
        for (uint8_t c = 0; c < FS_CLASSES; c++) {
            const Nearest &n = sketch_nearest(c);
            if (n.valid)
                printf("%lu NEAREST %u %u %u\n", (unsigned long)now_ms, c, n.track_id, n.range_mm);
        }
    } else {
        printf("%lu H %u %lu %u %u %u %u\n", (unsigned long)now_ms, p.seq, (unsigned long)p.t_ms, p.status,
               p.fps_x10, p.latency_ms, p.dropped_frames);
    }
}

static int hexval(int c) { return c <= '9' ? c - '0' : (c | 0x20) - 'a' + 10; }

static void push(const char *hex)
{
    for (const char *h = hex; h[0] && h[1]; h += 2) {
        if (pending_len == pending_cap) {
            pending_cap = pending_cap ? 2 * pending_cap : 4096;
            pending = (uint8_t *)realloc(pending, pending_cap);
            if (!pending)
                exit(3);
        }
        pending[pending_len++] = (uint8_t)(hexval(h[0]) * 16 + hexval(h[1]));
    }
}

int main()
{
    static char line[1 << 16];
    static char hex[1 << 16];
    unsigned long due = 0, end = 0;
    int have = 0; // a line read and not yet due
    setup();
    for (now_ms = 0;; now_ms++) {
        for (;;) {
            if (!have) {
                if (!fgets(line, sizeof line, stdin))
                    return 2; // no END line
                if (sscanf(line, "END %lu", &end) == 1) {
                    have = 2;
                } else if (sscanf(line, "%lu %65535s", &due, hex) == 2) {
                    have = 1;
                } else {
                    continue;
                }
            }
            if (have == 1 && due <= now_ms) {
                push(hex);
                have = 0;
                continue;
            }
            break;
        }
        loop();
        if (pending_pos == pending_len)
            pending_pos = pending_len = 0;
        if (have == 2 && now_ms >= end)
            break;
    }
    return 0;
}
