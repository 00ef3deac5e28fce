/* Thin AVR layer for the Arduino Mega 2560 (ATmega2560, 16 MHz), plain avr-libc.
 *
 * Owns the hardware: USART0 at 115200 baud (RX interrupt into a ring, TX polled from the
 * core's queue), Timer1 as a 1 kHz tick, the valve port, the e-stop input and the AVR
 * hardware watchdog. All protocol and motion logic is in core.cpp.
 */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "core.h"
#include "pins.h"

static struct Core core;
static volatile uint32_t ticks_ms;
static volatile uint8_t rx_ring[128];
static volatile uint8_t rx_head;
static uint8_t rx_tail;
static volatile uint8_t rx_lost;

/* MCUSR must be read and cleared, and the watchdog disabled, before anything else: a
 * watchdog reset leaves the watchdog running at its shortest period, which would reset
 * the MCU again before main() gets to configure it. */
uint8_t mcusr_at_boot __attribute__((section(".noinit")));
extern "C" void early_init(void) __attribute__((naked, used, section(".init3")));
extern "C" void early_init(void) {
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

ISR(TIMER1_COMPA_vect) { ticks_ms++; }

ISR(USART0_RX_vect) {
    uint8_t status = UCSR0A;
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (sizeof rx_ring - 1));
    /* A framing error or a full ring shows up as a CRC error at the core, counted there. */
    if ((status & (_BV(FE0) | _BV(DOR0))) || next == rx_tail) {
        rx_lost = 1;
        return;
    }
    rx_ring[rx_head] = b;
    rx_head = next;
}

static void hw_init(void) {
    VALVE_PORT = 0; /* phase 0 of every channel: all valves off */
    VALVE_DDR = 0xFF;
    ESTOP_DDR &= (uint8_t)~_BV(ESTOP_BIT);
    /* Pull-up with a normally-closed button to GND: closed (run) reads low; pressed, a
     * broken wire or an unplugged button reads high = stop. Fails safe. */
    ESTOP_PORT |= _BV(ESTOP_BIT);

    UCSR0A = _BV(U2X0);
    UBRR0 = (uint16_t)((F_CPU / (8UL * HOST_BAUD)) - 1); /* 16: 2.1 % error, as Arduino */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */

    TCCR1A = 0;
    TCCR1B = _BV(WGM12) | _BV(CS11) | _BV(CS10); /* CTC, clk/64 */
    OCR1A = (uint16_t)(F_CPU / 64UL / 1000UL - 1);
    TIMSK1 = _BV(OCIE1A);
}

static uint8_t reset_cause(uint8_t mcusr) {
    uint8_t r = 0;
    if (mcusr & _BV(PORF)) r |= RESET_POWER_ON;
    if (mcusr & _BV(EXTRF)) r |= RESET_EXTERNAL;
    if (mcusr & _BV(BORF)) r |= RESET_BROWN_OUT;
    if (mcusr & _BV(WDRF)) r |= RESET_WATCHDOG;
    if (mcusr & _BV(JTRF)) r |= RESET_JTAG;
    return r;
}

/* The boot counter in EEPROM: one more on every boot, so a host that sees it change knows
 * the MCU rebooted (positions and session lost) without guessing from uptimes. A write
 * per boot is far inside the EEPROM's 100,000 cycles. */
static uint16_t *const BOOT_COUNTER = (uint16_t *)0;

static uint16_t next_boot_id(void) {
    uint16_t id = (uint16_t)(eeprom_read_word(BOOT_COUNTER) + 1u);
    eeprom_update_word(BOOT_COUNTER, id);
    return id;
}

int main(void) {
    hw_init();
    core_init(&core, reset_cause(mcusr_at_boot), next_boot_id());
    /* 120 ms: the main loop runs every few microseconds; only a hang trips it, and a hung
     * MCU must stop driving valves long before the host watchdog's 500 ms. */
    wdt_enable(WDTO_120MS);
    sei();
    uint32_t done_ms = 0;
    for (;;) {
        wdt_reset();
        while (rx_tail != rx_head) {
            core_rx_byte(&core, rx_ring[rx_tail]);
            rx_tail = (uint8_t)((rx_tail + 1) & (sizeof rx_ring - 1));
        }
        if (rx_lost) {
            rx_lost = 0;
            core.rx_errors++;
        }
        uint32_t now;
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { now = ticks_ms; }
        while (done_ms != now) {
            done_ms++;
            uint8_t estop_active = (ESTOP_PIN & _BV(ESTOP_BIT)) ? 1 : 0;
            core_tick(&core, done_ms, estop_active);
        }
#ifdef NEEDLED_TEST_HANG_MS
        /* Test build only (make wdt-test): hang once, to prove the hardware watchdog
         * resets a stuck MCU; after that watchdog reset it runs normally. */
        if (done_ms >= NEEDLED_TEST_HANG_MS && !(mcusr_at_boot & _BV(WDRF)))
            for (;;) {
            }
#endif
        VALVE_PORT = core_valves(&core);
        if ((UCSR0A & _BV(UDRE0)) && core_tx_pending(&core)) UDR0 = core_tx_pop(&core);
    }
}
