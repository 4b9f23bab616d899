/* The receiver on a real 16-bit-int CPU: an ATmega328P program, run in simavr by
 * tests/edge/protocol/test_mcu_decoder.py. It feeds the bytes of er_stream[] (a generated header,
 * stream.h, in flash) to er_rx_feed and prints over UART0 the lines test_decoder.c prints on the
 * host, so the two outputs can be compared. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <stdlib.h>

#include "../edgerange_proto.h"
#include "stream.h" /* const uint8_t er_stream[] PROGMEM; const uint16_t er_stream_len */

static void put(char c)
{
    while (!(UCSR0A & _BV(UDRE0)))
        ;
    UDR0 = (uint8_t)c;
}

static void puts_(const char *s)
{
    while (*s)
        put(*s++);
}

static void put_num(uint32_t v)
{
    char buf[12];
    ultoa(v, buf, 10);
    puts_(buf);
}

static void put_u(uint32_t v)
{
    put(' ');
    put_num(v);
}

static void put_i(int32_t v)
{
    char buf[12];
    ltoa(v, buf, 10);
    put(' ');
    puts_(buf);
}

int main(void)
{
    static er_rx_t rx;
    static er_packet_t pkt;
    UCSR0B = _BV(TXEN0);
    er_rx_init(&rx);
    for (uint16_t i = 0; i < er_stream_len; i++) {
        int r = er_rx_feed(&rx, pgm_read_byte(&er_stream[i]), &pkt);
        if (r == ER_PACKET && pkt.type == ER_TYPE_TARGETS) {
            put('T');
            put_u(pkt.seq);
            put_u(pkt.t_ms);
            put_u(pkt.count);
            for (uint8_t k = 0; k < pkt.count; k++) {
                const er_target_t *t = &pkt.targets[k];
                put_u(t->track_id);
                put_u(t->class_id);
                put_u(t->confidence);
                put_i(t->x_mm);
                put_i(t->y_mm);
                put_i(t->z_mm);
                put_u(t->range_mm);
                put_u(t->sigma_mm);
                put_u(t->method);
                put_u(t->flags);
            }
            put('\n');
        } else if (r == ER_PACKET) {
            put('H');
            put_u(pkt.seq);
            put_u(pkt.t_ms);
            put_u(pkt.status);
            put_u(pkt.fps_x10);
            put_u(pkt.latency_ms);
            put_u(pkt.dropped_frames);
            put('\n');
        } else if (r < 0) {
            put('E');
            put_i(r);
            put('\n');
        }
    }
    puts_("# packets=");
    put_num(rx.packets);
    puts_(" errors=");
    put_num(rx.errors);
    put('\n');
    cli();
    sleep_cpu(); /* simavr ends the run here */
    return 0;
}
