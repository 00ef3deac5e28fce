# needled firmware: AVR build (default) and host build of the portable core.
#   make            build/needled.hex for the Arduino Mega 2560 (avr-gcc, avr-libc), sizes
#   make host       build/host/core_test, fw_pty and fw_script (gcc, for tests)
#   make simavr     build/sim/harness (simavr + uart_pty)
#   make wdt-test   build/wdt_test.elf: hangs once after 300 ms (hardware watchdog test)
#   make gen        regenerate src/protocol_gen.h and the host table from protocol.toml
#   make flash PORT=/dev/ttyACM0   upload with avrdude (wiring bootloader)
MCU      ?= atmega2560
F_CPU    ?= 16000000UL
BUILD    ?= build
AVRCXX   ?= avr-g++
OBJCOPY  ?= avr-objcopy
AVRSIZE  ?= avr-size
HOSTCXX  ?= g++
HOSTCC   ?= gcc
PORT     ?= /dev/ttyACM0

SRC      := src/core.cpp src/main_avr.cpp
HDR      := src/core.h src/pins.h src/protocol_gen.h
AVRFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu++11 -Wall -Wextra -Werror \
            -fno-exceptions -fno-rtti -ffunction-sections -fdata-sections -Wl,--gc-sections
HOSTFLAGS:= -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all -std=gnu++11 -Wall -Wextra -Werror -Isrc

.PHONY: all host simavr gen clean flash size wdt-test

all: $(BUILD)/needled.hex size

$(BUILD)/needled.elf: $(SRC) $(HDR)
	@mkdir -p $(BUILD)
	$(AVRCXX) $(AVRFLAGS) -o $@ $(SRC)

$(BUILD)/needled.hex: $(BUILD)/needled.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(BUILD)/needled.elf
	$(AVRSIZE) --format=avr --mcu=$(MCU) $< 2>/dev/null || $(AVRSIZE) $<

# A variant that hangs 300 ms after boot (never flashed): the hardware watchdog test.
wdt-test: $(BUILD)/wdt_test.elf

$(BUILD)/wdt_test.elf: $(SRC) $(HDR)
	@mkdir -p $(BUILD)
	$(AVRCXX) $(AVRFLAGS) -DNEEDLED_TEST_HANG_MS=300 -o $@ $(SRC)

host: $(BUILD)/host/core_test $(BUILD)/host/fw_pty $(BUILD)/host/fw_script

$(BUILD)/host/core_test: host/core_test.cpp src/core.cpp $(HDR)
	@mkdir -p $(BUILD)/host
	$(HOSTCXX) $(HOSTFLAGS) -o $@ host/core_test.cpp src/core.cpp

$(BUILD)/host/fw_script: host/fw_script.cpp src/core.cpp $(HDR)
	@mkdir -p $(BUILD)/host
	$(HOSTCXX) $(HOSTFLAGS) -o $@ host/fw_script.cpp src/core.cpp

$(BUILD)/host/fw_pty: host/fw_pty.cpp src/core.cpp $(HDR)
	@mkdir -p $(BUILD)/host
	$(HOSTCXX) $(HOSTFLAGS) -o $@ host/fw_pty.cpp src/core.cpp -lutil

simavr: $(BUILD)/sim/harness

$(BUILD)/sim/harness: sim/harness.c
	@mkdir -p $(BUILD)/sim
	$(HOSTCC) -O2 -Wall -Wextra -I/usr/include/simavr -o $@ $< -lsimavr -lsimavrparts -lelf -lpthread -lutil

gen:
	python3 tools/gen_protocol.py

flash: $(BUILD)/needled.hex
	avrdude -p $(MCU) -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
