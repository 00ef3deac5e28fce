/* Portable firmware core; see core.h and ../PROTOCOL.md. */
#include "core.h"

#include <string.h>

/* T-26 four-phase Gray code for valves (A, B): one valve changes per step, so a step never
 * passes through an intermediate chamber pressurisation. Forward = increasing phase. */
static const uint8_t GRAY[4] = {0x0, 0x1, 0x3, 0x2};

/* Default setpoint window at power-up, before the host narrows it (SET_LIMITS): wide enough
 * for any joint's full travel (340 steps rotation) from an unknown start in either direction. */
#define DEFAULT_MIN_STEPS (-400)
#define DEFAULT_MAX_STEPS 400

uint16_t core_crc16(const uint8_t *data, uint16_t len, uint16_t crc) {
    /* CRC-16/CCITT-FALSE, bitwise: 4 us/byte on the Mega is cheap next to 87 us per byte
     * on the wire, and a table would cost 512 bytes of RAM or flash reads. */
    for (uint16_t i = 0; i < len; i++) {
        crc ^= (uint16_t)data[i] << 8;
        for (uint8_t k = 0; k < 8; k++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

uint16_t core_cobs_encode(const uint8_t *in, uint16_t len, uint8_t *out) {
    uint16_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (uint16_t i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

uint16_t core_cobs_decode(const uint8_t *in, uint16_t len, uint8_t *out) {
    uint16_t i = 0, o = 0;
    while (i < len) {
        uint8_t code = in[i++];
        if (code == 0) return 0;
        for (uint8_t k = 1; k < code; k++) {
            if (i >= len || in[i] == 0) return 0;
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < len) out[o++] = 0;
    }
    return o;
}

static void tx_frame(struct Core *c, uint8_t type, uint16_t seq, const void *body, uint8_t n) {
    uint8_t raw[PROTO_MAX_FRAME_BYTES];
    uint8_t enc[PROTO_MAX_FRAME_BYTES + 3];
    raw[0] = type;
    raw[1] = (uint8_t)(seq & 0xFF);
    raw[2] = (uint8_t)(seq >> 8);
    if (n) memcpy(raw + 3, body, n);
    uint16_t crc = core_crc16(raw, (uint16_t)(n + 3), 0xFFFF);
    raw[n + 3] = (uint8_t)(crc & 0xFF);
    raw[n + 4] = (uint8_t)(crc >> 8);
    uint16_t m = core_cobs_encode(raw, (uint16_t)(n + 5), enc);
    enc[m++] = 0;
    /* All or nothing: a half-queued frame would only be a CRC error at the host. */
    if ((uint16_t)(CORE_TX_SIZE - core_tx_pending(c)) <= m) {
        c->tx_dropped++;
        return;
    }
    for (uint16_t i = 0; i < m; i++) {
        c->tx_buf[c->tx_head] = enc[i];
        c->tx_head = (uint16_t)((c->tx_head + 1) & (CORE_TX_SIZE - 1));
    }
}

uint16_t core_tx_pending(const struct Core *c) {
    return (uint16_t)((c->tx_head - c->tx_tail) & (CORE_TX_SIZE - 1));
}

uint8_t core_tx_pop(struct Core *c) {
    uint8_t b = c->tx_buf[c->tx_tail];
    c->tx_tail = (uint16_t)((c->tx_tail + 1) & (CORE_TX_SIZE - 1));
    return b;
}

static uint8_t moving_mask(const struct Core *c) {
    uint8_t m = 0;
    for (uint8_t i = 0; i < PROTO_CHANNELS; i++)
        if (c->ch[i].position != c->ch[i].target) m |= (uint8_t)(1u << i);
    return m;
}

static void send_state(struct Core *c) {
    struct msg_state_t s;
    s.uptime_ms = c->now_ms;
    s.last_seq = c->last_seq;
    s.cmd_count = c->cmd_count;
    s.rx_errors = c->rx_errors;
    s.faults = c->faults;
    s.moving_mask = moving_mask(c);
    s.stop_reason = c->stop_reason;
    s.valves = core_valves(c);
    for (uint8_t i = 0; i < PROTO_CHANNELS; i++) {
        s.position_steps[i] = c->ch[i].position;
        s.target_steps[i] = c->ch[i].target;
    }
    s.boot_id = c->boot_id;
    s.tx_dropped = c->tx_dropped;
    tx_frame(c, MSG_STATE, c->report_seq++, &s, sizeof s);
    c->last_report_ms = c->now_ms;
    c->report_now = 0;
}

/* Stop the channels in mask: no new phase starts, the valves keep the current one (the
 * pneumatic steppers hold while pressurised). Returns 1 if any of them was moving. */
static uint8_t stop_channels(struct Core *c, uint8_t mask, uint8_t reason) {
    uint8_t was = moving_mask(c) & mask;
    for (uint8_t i = 0; i < PROTO_CHANNELS; i++)
        if (mask & (1u << i)) c->ch[i].target = c->ch[i].position;
    if (was || reason == STOP_REASON_WATCHDOG || reason == STOP_REASON_ESTOP) {
        c->stop_reason = reason;
        c->report_now = 1;
    }
    return was;
}

static void shutdown(struct Core *c, uint8_t fault, uint8_t reason) {
    /* Every safety monitor ends here: latch the fault, stop all, report at once. */
    if (c->faults & fault) return;
    c->faults |= fault;
    stop_channels(c, 0xFF, reason);
}

void core_init(struct Core *c, uint8_t reset_cause, uint16_t boot_id) {
    memset(c, 0, sizeof *c);
    c->reset_cause = reset_cause;
    c->boot_id = boot_id;
    for (uint8_t i = 0; i < PROTO_CHANNELS; i++) {
        c->ch[i].min_steps = DEFAULT_MIN_STEPS;
        c->ch[i].max_steps = DEFAULT_MAX_STEPS;
        c->ch[i].max_rate_chz = PROTO_DEFAULT_RATE_CHZ;
    }
}

uint8_t core_valves(const struct Core *c) {
    uint8_t v = 0;
    for (uint8_t i = 0; i < PROTO_CHANNELS; i++)
        v |= (uint8_t)(GRAY[c->ch[i].phase & 3] << (2 * i));
    return v;
}

static void respond(struct Core *c, uint16_t seq, uint8_t type, uint8_t cmd, uint16_t arg) {
    if (type == MSG_ACK) {
        struct msg_ack_t a = {cmd, arg};
        tx_frame(c, MSG_ACK, seq, &a, sizeof a);
    } else {
        struct msg_nak_t n = {cmd, (uint8_t)arg};
        tx_frame(c, MSG_NAK, seq, &n, sizeof n);
    }
}

/* Execute a sequenced command; returns ERR_NONE or the NAK code. */
static uint8_t execute(struct Core *c, uint8_t type, const uint8_t *body) {
    switch (type) {
    case MSG_MOVE: {
        struct msg_move_t m;
        memcpy(&m, body, sizeof m);
        if (m.channel >= PROTO_CHANNELS) return ERR_BAD_CHANNEL;
        struct Channel *ch = &c->ch[m.channel];
        if (c->faults) return ERR_FAULT_LATCHED;
        if (m.target_steps < ch->min_steps || m.target_steps > ch->max_steps)
            return ERR_OUT_OF_RANGE;
        if (m.rate_chz == 0 || m.rate_chz > ch->max_rate_chz) return ERR_RATE_TOO_HIGH;
        /* A new move starts its first phase on the next tick; a retarget keeps the phase
         * timing so a stream of setpoints cannot exceed the rate. */
        if (ch->position == ch->target) ch->acc = CORE_STEP_UNIT_CHZ;
        ch->target = m.target_steps;
        ch->rate_chz = m.rate_chz;
        if (ch->target != ch->position) c->stop_reason = STOP_REASON_NONE;
        return ERR_NONE;
    }
    case MSG_STOP: {
        struct msg_stop_t s;
        memcpy(&s, body, sizeof s);
        stop_channels(c, s.channel_mask, STOP_REASON_STOP_COMMAND);
        c->report_now = 1;
        return ERR_NONE;
    }
    case MSG_SET_ZERO: {
        struct msg_set_zero_t z;
        memcpy(&z, body, sizeof z);
        if (z.channel >= PROTO_CHANNELS) return ERR_BAD_CHANNEL;
        struct Channel *ch = &c->ch[z.channel];
        if (ch->position != ch->target) return ERR_BUSY;
        ch->position = ch->target = z.position_steps;
        c->report_now = 1;
        return ERR_NONE;
    }
    case MSG_SET_LIMITS: {
        struct msg_set_limits_t l;
        memcpy(&l, body, sizeof l);
        if (l.channel >= PROTO_CHANNELS) return ERR_BAD_CHANNEL;
        struct Channel *ch = &c->ch[l.channel];
        if (ch->position != ch->target) return ERR_BUSY;
        if (l.min_steps > l.max_steps || l.max_rate_chz == 0 ||
            l.max_rate_chz > PROTO_MAX_RATE_CHZ)
            return ERR_BAD_LIMITS;
        ch->min_steps = l.min_steps;
        ch->max_steps = l.max_steps;
        ch->max_rate_chz = l.max_rate_chz;
        return ERR_NONE;
    }
    case MSG_CLEAR_FAULTS:
        if (c->estop_active) return ERR_ESTOP_ACTIVE;
        c->faults = 0;
        c->report_now = 1;
        return ERR_NONE;
    }
    return ERR_UNKNOWN_MESSAGE;
}

static int8_t body_len(uint8_t type) {
    switch (type) {
    case MSG_IDENTIFY: return MSG_IDENTIFY_LEN;
    case MSG_HEARTBEAT: return MSG_HEARTBEAT_LEN;
    case MSG_MOVE: return MSG_MOVE_LEN;
    case MSG_STOP: return MSG_STOP_LEN;
    case MSG_SET_ZERO: return MSG_SET_ZERO_LEN;
    case MSG_SET_LIMITS: return MSG_SET_LIMITS_LEN;
    case MSG_CLEAR_FAULTS: return MSG_CLEAR_FAULTS_LEN;
    }
    return -1;
}

uint8_t core_handle_frame(struct Core *c, const uint8_t *f, uint16_t len) {
    if (len < 5) {
        c->rx_errors++;
        return 0;
    }
    uint16_t crc = (uint16_t)(f[len - 2] | (f[len - 1] << 8));
    if (core_crc16(f, (uint16_t)(len - 2), 0xFFFF) != crc) {
        c->rx_errors++;
        return 0;
    }
    uint8_t type = f[0];
    uint16_t seq = (uint16_t)(f[1] | (f[2] << 8));
    const uint8_t *body = f + 3;
    uint16_t n = (uint16_t)(len - 5);
    int8_t want = body_len(type);
    /* An intact frame we cannot use is answered (the host learns why) but does not feed
     * the watchdog: only frames this firmware understands prove the host is sane. */
    if (want < 0) {
        respond(c, seq, MSG_NAK, type, ERR_UNKNOWN_MESSAGE);
        return 0;
    }
    if (n != (uint16_t)want) {
        respond(c, seq, MSG_NAK, type, ERR_BAD_LENGTH);
        return 0;
    }
    c->last_valid_ms = c->now_ms;
    if (type == MSG_HEARTBEAT) return 1;
    if (type == MSG_IDENTIFY) {
        struct msg_identify_t id;
        memcpy(&id, body, sizeof id);
        struct msg_identify_reply_t r;
        r.protocol_version = PROTO_VERSION;
        r.table_crc = PROTO_TABLE_CRC;
        r.firmware_version = PROTO_FIRMWARE_VERSION;
        r.channels = PROTO_CHANNELS;
        r.max_rate_chz = PROTO_MAX_RATE_CHZ;
        r.report_period_ms = PROTO_REPORT_PERIOD_MS;
        r.host_watchdog_ms = PROTO_HOST_WATCHDOG_MS;
        r.reset_cause = c->reset_cause;
        r.boot_id = c->boot_id;
        if (id.host_protocol_version == PROTO_VERSION) {
            c->identified = 1;
            c->last_seq = seq;
            c->last_resp_type = 0;
        }
        tx_frame(c, MSG_IDENTIFY_REPLY, seq, &r, sizeof r);
        return 1;
    }
    if (!c->identified) {
        respond(c, seq, MSG_NAK, type, ERR_NOT_IDENTIFIED);
        return 1;
    }
    uint16_t d = (uint16_t)(seq - c->last_seq);
    if (d == 0) {
        /* Duplicate (our answer was lost): repeat the answer, never the action. */
        if (c->last_resp_type)
            respond(c, seq, c->last_resp_type, c->last_resp_cmd, c->last_resp_arg);
        else
            respond(c, seq, MSG_NAK, type, ERR_STALE_SEQ);
        return 1;
    }
    if (d >= 0x8000u) {
        respond(c, seq, MSG_NAK, type, ERR_STALE_SEQ);
        return 1;
    }
    uint8_t err = execute(c, type, body);
    c->last_seq = seq;
    c->last_resp_cmd = type;
    if (err == ERR_NONE) {
        c->cmd_count++;
        c->last_resp_type = MSG_ACK;
        c->last_resp_arg = crc;
    } else {
        c->last_resp_type = MSG_NAK;
        c->last_resp_arg = err;
    }
    respond(c, seq, c->last_resp_type, type, c->last_resp_arg);
    return 1;
}

void core_rx_byte(struct Core *c, uint8_t b) {
    if (b != 0) {
        if (c->rx_len < CORE_RX_ENC_MAX)
            c->rx_buf[c->rx_len++] = b;
        else
            c->rx_overflow = 1;
        return;
    }
    if (c->rx_overflow) {
        c->rx_errors++;
    } else if (c->rx_len > 0) {
        uint8_t frame[CORE_RX_ENC_MAX];
        uint16_t n = core_cobs_decode(c->rx_buf, c->rx_len, frame);
        /* The buffer holds one byte more than the longest encoding of a 48-byte frame;
         * a longer frame that fits it is as malformed as one that does not. */
        if (n == 0 || n > PROTO_MAX_FRAME_BYTES)
            c->rx_errors++;
        else
            core_handle_frame(c, frame, n);
    }
    c->rx_len = 0;
    c->rx_overflow = 0;
}

static void step_channel(struct Core *c, uint8_t i) {
    struct Channel *ch = &c->ch[i];
    if (ch->position == ch->target) return;
    ch->acc += ch->rate_chz;
    if (ch->acc < CORE_STEP_UNIT_CHZ) return;
    ch->acc -= CORE_STEP_UNIT_CHZ;
    if (ch->acc >= CORE_STEP_UNIT_CHZ) ch->acc = 0; /* after a retarget: never burst */
    if (ch->target > ch->position) {
        ch->position++;
        ch->phase = (uint8_t)((ch->phase + 1) & 3);
    } else {
        ch->position--;
        ch->phase = (uint8_t)((ch->phase + 3) & 3);
    }
    if (ch->position == ch->target) {
        c->stop_reason = STOP_REASON_REACHED;
        c->report_now = 1;
    }
}

void core_tick(struct Core *c, uint32_t now_ms, uint8_t estop_active) {
    c->now_ms = now_ms;
    c->estop_active = estop_active;
    if (estop_active) shutdown(c, FAULT_ESTOP, STOP_REASON_ESTOP);
    /* The host watchdog arms with the first session: a firmware waiting for its host
     * after power-up is not a fault. */
    if (c->identified && (uint32_t)(now_ms - c->last_valid_ms) >= PROTO_HOST_WATCHDOG_MS)
        shutdown(c, FAULT_WATCHDOG, STOP_REASON_WATCHDOG);
    for (uint8_t i = 0; i < PROTO_CHANNELS; i++) step_channel(c, i);
    if (c->report_now || (uint32_t)(now_ms - c->last_report_ms) >= PROTO_REPORT_PERIOD_MS)
        send_state(c);
}
