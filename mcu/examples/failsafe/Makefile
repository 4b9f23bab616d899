# The reference failsafe sketch: a host build for the tests and an AVR build (ATmega328P).
#
#   make host   build/failsafe_host: replays a recorded stream (see hal_host.cpp)
#   make avr    build/failsafe.elf and .hex for the ATmega328P, and its flash/RAM use (avr-size)
#   FAILSAFE_TIMEOUT_MS=N changes the timeout of both (default 250 ms)

CC ?= cc
CXX ?= c++
AVR_CC ?= avr-gcc
AVR_CXX ?= avr-g++
AVR_MCU ?= atmega328p
BUILD ?= build
WARN = -Wall -Wextra -Werror
DEFS = $(if $(FAILSAFE_TIMEOUT_MS),-DFAILSAFE_TIMEOUT_MS=$(FAILSAFE_TIMEOUT_MS))
PROTO = ../../edgerange_proto.c
LOGIC = failsafe.cpp sketch.cpp

.PHONY: host avr clean

$(BUILD):
	mkdir -p $(BUILD)

host: | $(BUILD)
	$(CC) -std=c99 -O2 $(WARN) -pedantic -c $(PROTO) -o $(BUILD)/proto_host.o
	$(CXX) -std=c++11 -O2 $(WARN) $(DEFS) -o $(BUILD)/failsafe_host $(LOGIC) hal_host.cpp $(BUILD)/proto_host.o

avr: | $(BUILD)
	$(AVR_CC) -mmcu=$(AVR_MCU) -std=c99 -Os $(WARN) -pedantic -c $(PROTO) -o $(BUILD)/proto_avr.o
	$(AVR_CXX) -mmcu=$(AVR_MCU) -std=c++11 -Os $(WARN) $(DEFS) -fno-exceptions -fno-rtti \
	  -ffunction-sections -fdata-sections -Wl,--gc-sections \
	  -o $(BUILD)/failsafe.elf $(LOGIC) hal_avr.cpp $(BUILD)/proto_avr.o
	avr-objcopy -O ihex -R .eeprom $(BUILD)/failsafe.elf $(BUILD)/failsafe.hex
	avr-size --format=avr --mcu=$(AVR_MCU) $(BUILD)/failsafe.elf

clean:
	rm -rf $(BUILD)
