/* Portable firmware core: framing, protocol, stepping, watchdog, reports.
 *
 * No hardware access: the AVR layer (main_avr.cpp) and the host build (host/) feed it
 * received bytes and a 1 kHz tick with the e-stop level, and read back the valve byte and
 * bytes to transmit. Everything here is deterministic given those inputs, so the host
 * tests exercise the same code that runs on the Mega.
 */
#ifndef NEEDLED_CORE_H
#define NEEDLED_CORE_H

#include <stdint.h>

#include "protocol_gen.h"

#define CORE_TX_SIZE 256u            /* power of two: ring index masks */
#define CORE_RX_ENC_MAX (PROTO_MAX_FRAME_BYTES + 2u)
#define CORE_STEP_UNIT_CHZ 100000u  /* 1000 ticks/s * 100 (rate is in 0.01 steps/s) */

struct Channel {
    int16_t position;   /* steps, relative to power-up or the last SET_ZERO */
    int16_t target;     /* steps; == position when holding */
    uint16_t rate_chz;  /* commanded step rate, 0.01 steps/s */
    uint32_t acc;       /* step phase accumulator, in CORE_STEP_UNIT_CHZ per step */
    uint8_t phase;      /* Gray-code phase 0..3, independent of position (SET_ZERO) */
    int16_t min_steps;
    int16_t max_steps;
    uint16_t max_rate_chz;
};

struct Core {
    struct Channel ch[PROTO_CHANNELS];
    uint32_t now_ms;
    uint32_t last_valid_ms;   /* last valid host frame, for the host watchdog */
    uint32_t last_report_ms;
    uint16_t report_seq;
    uint16_t last_seq;        /* last accepted sequenced command */
    uint16_t cmd_count;       /* sequenced commands executed */
    uint16_t rx_errors;       /* framing / CRC / overflow errors, counted, never acted on */
    uint16_t tx_dropped;      /* frames not queued (transmit ring full), reported in STATE */
    uint16_t boot_id;         /* differs on every boot (AVR: an EEPROM counter) */
    uint8_t identified;       /* a session exists (IDENTIFY seen since boot) */
    uint8_t faults;           /* FAULT_* bits, latched */
    uint8_t stop_reason;
    uint8_t estop_active;
    uint8_t report_now;
    uint8_t reset_cause;
    /* Cached answer to last_seq, re-sent verbatim for a duplicate. */
    uint8_t last_resp_type;
    uint8_t last_resp_cmd;
    uint16_t last_resp_arg;
    /* Receive state: COBS bytes of the frame being received. */
    uint8_t rx_buf[CORE_RX_ENC_MAX];
    uint8_t rx_len;
    uint8_t rx_overflow;
    /* Transmit ring. */
    uint8_t tx_buf[CORE_TX_SIZE];
    uint16_t tx_head;
    uint16_t tx_tail;
};

/* boot_id: a value this boot does not share with the one before it (see PROTOCOL.md). */
void core_init(struct Core *c, uint8_t reset_cause, uint16_t boot_id);
/* One received byte. */
void core_rx_byte(struct Core *c, uint8_t b);
/* Advance time to now_ms (called every millisecond); estop_active = 1 while the e-stop is pressed (AVR: input high). */
void core_tick(struct Core *c, uint32_t now_ms, uint8_t estop_active);
/* Valve outputs: bit 2*ch = valve A, bit 2*ch+1 = valve B of channel ch. */
uint8_t core_valves(const struct Core *c);
/* Transmit side: number of bytes queued, and pop one. */
uint16_t core_tx_pending(const struct Core *c);
uint8_t core_tx_pop(struct Core *c);

/* Exposed for the host tests. */
uint16_t core_crc16(const uint8_t *data, uint16_t len, uint16_t crc);
/* COBS: returns encoded/decoded length, 0 on a malformed input. */
uint16_t core_cobs_encode(const uint8_t *in, uint16_t len, uint8_t *out);
uint16_t core_cobs_decode(const uint8_t *in, uint16_t len, uint8_t *out);
/* Handle one decoded frame (type, seq, body, crc); returns 1 if it was valid. */
uint8_t core_handle_frame(struct Core *c, const uint8_t *frame, uint16_t len);

#endif
