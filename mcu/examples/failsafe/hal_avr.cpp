// HAL of the sketch on an ATmega328P at 16 MHz (Arduino Uno/Nano pinout): UART0 RX at 115200 baud
// into a ring buffer, Timer0 as a 1 ms clock, the motor-enable line on PB0 (pin 8). main() runs
// setup() once and loop() forever, as the Arduino core would.
#include <avr/interrupt.h>
#include <avr/io.h>

#include "hal.h"

#ifndef F_CPU
#define F_CPU 16000000UL
#endif
#define BAUD 115200UL
#define RX_SIZE 64 // power of two; at 115200 baud it holds 5.5 ms of bytes

static volatile uint32_t ms_count;
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;

ISR(TIMER0_COMPA_vect) { ms_count++; }

ISR(USART_RX_vect)
{
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next != rx_tail) { // a full buffer drops the byte: the CRC then drops the frame
        rx_buf[rx_head] = byte;
        rx_head = next;
    }
}

void hal_init()
{
    DDRB |= _BV(DDB0);
    PORTB &= (uint8_t)~_BV(PORTB0);
    // Timer0, CTC mode, prescaler 64: 16 MHz / 64 / 250 = 1 kHz.
    TCCR0A = _BV(WGM01);
    TCCR0B = _BV(CS01) | _BV(CS00);
    OCR0A = 249;
    TIMSK0 = _BV(OCIE0A);
    // UART0, double speed: UBRR = F_CPU / (8 * BAUD) - 1 = 16 (2.1 % error at 115200).
    UCSR0A = _BV(U2X0);
    UBRR0 = (uint16_t)(F_CPU / (8UL * BAUD) - 1);
    UCSR0B = _BV(RXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    sei();
}

uint32_t hal_millis()
{
    uint8_t sreg = SREG;
    cli();
    uint32_t ms = ms_count;
    SREG = sreg;
    return ms;
}

int hal_serial_read()
{
    if (rx_tail == rx_head)
        return -1;
    uint8_t byte = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1) & (RX_SIZE - 1));
    return byte;
}

void hal_motor_enable(bool on)
{
    if (on)
        PORTB |= _BV(PORTB0);
    else
        PORTB &= (uint8_t)~_BV(PORTB0);
}

void hal_packet(const er_packet_t &) {}

void setup();
void loop();

int main()
{
    setup();
    for (;;)
        loop();
}
