// Reference sketch: edgerange binary protocol in, motor-enable line out. Arduino-style setup()
// and loop(), plain C++ over the HAL of hal.h (no Arduino core needed).
//
// The motor-enable line goes low when no fresh TARGETS or HEARTBEAT arrived for
// FAILSAFE_TIMEOUT_MS, or when the last HEARTBEAT says the camera or the detector is down
// (failsafe.h). The nearest target of each class is in failsafe.nearest(class_id): use it to
// slow down or steer; it is cleared whenever the data goes stale.
#include "failsafe.h"
#include "hal.h"

#ifndef FAILSAFE_TIMEOUT_MS
#define FAILSAFE_TIMEOUT_MS 250 // a few TARGETS periods at 15-30 fps; heartbeats come every 500 ms
#endif

static Failsafe failsafe(FAILSAFE_TIMEOUT_MS);

const Nearest &sketch_nearest(uint8_t class_id) { return failsafe.nearest(class_id); }

void setup()
{
    hal_init();
    hal_motor_enable(false);
}

void loop()
{
    int c;
    while ((c = hal_serial_read()) >= 0) {
        if (failsafe.on_byte((uint8_t)c, hal_millis()) == ER_PACKET)
            hal_packet(failsafe.last_packet());
    }
    hal_motor_enable(failsafe.motors_enabled(hal_millis()));
    // Application code goes here, e.g. slow down when failsafe.nearest(0).range_mm is small.
}
