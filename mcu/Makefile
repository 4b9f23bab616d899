# The MCU receiver: host test, and freestanding builds for Cortex-M and AVR where their
# compilers are installed (Debian: gcc-arm-none-eabi; gcc-avr avr-libc).
#
#   make test      build and run the host test (test_decoder.c reads a hex stream on stdin)
#   make cortex-m  compile edgerange_proto.c for Cortex-M0+ (arm-none-eabi-gcc), print its size
#   make avr       compile edgerange_proto.c and the example sketch for the ATmega328P, print sizes
#   make all       whichever of those the installed compilers allow
#   make clean

CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
AVR_CXX ?= avr-g++
AVR_CC ?= avr-gcc
AVR_MCU ?= atmega328p
BUILD ?= build
WARN = -Wall -Wextra -Werror -pedantic
CFLAGS_HOST = -std=c99 -O2 $(WARN) -Wconversion

.PHONY: all test cortex-m avr clean

all: test
	@if command -v $(ARM_CC) >/dev/null 2>&1; then $(MAKE) --no-print-directory cortex-m; \
	 else echo "make: $(ARM_CC) not installed; Cortex-M build skipped"; fi
	@if command -v $(AVR_CC) >/dev/null 2>&1; then $(MAKE) --no-print-directory avr; \
	 else echo "make: $(AVR_CC) not installed; AVR build skipped"; fi

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/test_decoder: edgerange_proto.c edgerange_proto.h test_decoder.c | $(BUILD)
	$(CC) $(CFLAGS_HOST) -o $@ edgerange_proto.c test_decoder.c

# The host test: a HEARTBEAT v1 and v2 (docs/protocol.md's worked examples) and garbage in,
# two packets and one error out.
test: $(BUILD)/test_decoder
	printf '%s' '0401020d03f4010102 0f042a011f010103041600 ffff00 04 02 02 0d 03 f4 01 01 02 16 02 0f 04 2a 01 1f 01 01 05 70 d3 ec 14 00' \
	  | $(BUILD)/test_decoder > $(BUILD)/test_decoder.out
	printf 'H 13 500 15 298 31 0\nE -1\nH 13 500 15 298 31 0\n# packets=2 errors=1\n' | diff - $(BUILD)/test_decoder.out
	@echo "mcu host test: OK"

cortex-m: | $(BUILD)
	$(ARM_CC) -mcpu=cortex-m0plus -mthumb -std=c99 -Os $(WARN) -ffreestanding -c edgerange_proto.c -o $(BUILD)/edgerange_proto.cm0.o
	arm-none-eabi-size $(BUILD)/edgerange_proto.cm0.o

avr: | $(BUILD)
	$(AVR_CC) -mmcu=$(AVR_MCU) -std=c99 -Os $(WARN) -ffreestanding -c edgerange_proto.c -o $(BUILD)/edgerange_proto.avr.o
	avr-size $(BUILD)/edgerange_proto.avr.o
	@if [ -f examples/failsafe/failsafe.cpp ]; then $(MAKE) --no-print-directory -C examples/failsafe avr; fi

clean:
	rm -rf $(BUILD)
