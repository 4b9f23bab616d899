// The sketch's whole view of the hardware. hal_avr.cpp implements it on an ATmega328P (UART0 at
// 115200 baud, a 1 ms timer, the motor-enable line on PB0 = Arduino pin 8); hal_host.cpp on a PC
// for the tests (a recorded byte stream replayed on a simulated clock).
#ifndef EDGERANGE_HAL_H
#define EDGERANGE_HAL_H

#include <stdint.h>

extern "C" {
#include "../../edgerange_proto.h"
}

void hal_init();
uint32_t hal_millis();       // milliseconds since start, wraps at 2^32
int hal_serial_read();       // the next received byte, or -1 when none is waiting
void hal_motor_enable(bool on); // drive the motor-enable GPIO (low = motors stopped)
void hal_packet(const er_packet_t &pkt); // a packet was accepted (the host build logs it; no-op on AVR)

#endif
