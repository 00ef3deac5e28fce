/* Host tests of the portable core: COBS/CRC properties, a randomized decoder fuzz with
 * corruption, and the sequencing / watchdog / e-stop rules. Deterministic (fixed seeds).
 * Usage: core_test [iterations]. Prints one line per check; exit 1 on the first failure. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "core.h"

static unsigned long long rng_state = 0x9E3779B97F4A7C15ull;
static uint32_t rnd(void) { /* xorshift64*: reproducible across libcs */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (uint32_t)((rng_state * 2685821657736338717ull) >> 32);
}

#define CHECK(cond, ...)                                                 \
    do {                                                                 \
        if (!(cond)) {                                                   \
            printf("FAIL %s:%d: ", __FILE__, __LINE__);                  \
            printf(__VA_ARGS__);                                         \
            printf("\n");                                                \
            exit(1);                                                     \
        }                                                                \
    } while (0)

/* Frames the core answered, decoded from its TX queue. */
struct Out {
    uint8_t type;
    uint16_t seq;
    uint8_t body[PROTO_MAX_FRAME_BYTES];
    uint8_t len;
};

static int drain(struct Core *c, struct Out *out, int max) {
    static uint8_t enc[1024];
    static int n = 0;
    int got = 0;
    while (core_tx_pending(c)) {
        uint8_t b = core_tx_pop(c);
        if (b != 0) {
            enc[n++] = b;
            continue;
        }
        uint8_t raw[PROTO_MAX_FRAME_BYTES + 4];
        uint16_t m = core_cobs_decode(enc, (uint16_t)n, raw);
        n = 0;
        CHECK(m >= 5, "core sent a short frame");
        CHECK(core_crc16(raw, (uint16_t)(m - 2), 0xFFFF) == (uint16_t)(raw[m - 2] | raw[m - 1] << 8),
              "core sent a bad CRC");
        if (got < max) {
            out[got].type = raw[0];
            out[got].seq = (uint16_t)(raw[1] | raw[2] << 8);
            out[got].len = (uint8_t)(m - 5);
            memcpy(out[got].body, raw + 3, m - 5);
        }
        got++;
    }
    return got;
}

/* The first answer (ACK/NAK/IDENTIFY_REPLY) among drained frames, skipping STATE reports. */
static struct Out *answer(struct Out *out, int k) {
    for (int i = 0; i < k && i < 64; i++)
        if (out[i].type != MSG_STATE) return &out[i];
    static struct Out none;
    none.type = 0xFF;
    return &none;
}

static uint16_t frame(uint8_t type, uint16_t seq, const void *body, uint8_t n, uint8_t *wire,
                      uint16_t *crc_out) {
    uint8_t raw[PROTO_MAX_FRAME_BYTES];
    raw[0] = type;
    raw[1] = (uint8_t)seq;
    raw[2] = (uint8_t)(seq >> 8);
    if (n) memcpy(raw + 3, body, n);
    uint16_t crc = core_crc16(raw, (uint16_t)(n + 3), 0xFFFF);
    raw[n + 3] = (uint8_t)crc;
    raw[n + 4] = (uint8_t)(crc >> 8);
    if (crc_out) *crc_out = crc;
    uint16_t m = core_cobs_encode(raw, (uint16_t)(n + 5), wire);
    wire[m++] = 0;
    return m;
}

static void feed(struct Core *c, const uint8_t *w, uint16_t n) {
    for (uint16_t i = 0; i < n; i++) core_rx_byte(c, w[i]);
}

static void identify(struct Core *c, uint16_t seq) {
    uint8_t w[64];
    struct msg_identify_t id = {PROTO_VERSION};
    feed(c, w, frame(MSG_IDENTIFY, seq, &id, sizeof id, w, NULL));
}

static void test_cobs_crc(int iters) {
    const uint8_t v[] = "123456789";
    CHECK(core_crc16(v, 9, 0xFFFF) == 0x29B1, "CRC-16/CCITT-FALSE check value");
    for (int it = 0; it < iters; it++) {
        uint8_t in[300], enc[310], dec[310];
        uint16_t n = (uint16_t)(rnd() % 300);
        for (uint16_t i = 0; i < n; i++) in[i] = (rnd() % 4 == 0) ? 0 : (uint8_t)rnd();
        uint16_t m = core_cobs_encode(in, n, enc);
        CHECK(m <= n + n / 254 + 1, "COBS overhead");
        for (uint16_t i = 0; i < m; i++) CHECK(enc[i] != 0, "zero in COBS output");
        uint16_t k = core_cobs_decode(enc, m, dec);
        CHECK(k == n && memcmp(in, dec, n) == 0, "COBS round trip (n=%u)", n);
    }
    printf("ok cobs_crc %d\n", iters);
}

/* Stream valid commands through a line that flips, drops and inserts bytes; the core must
 * never execute a frame it was not sent, never execute one twice, and never crash. */
static void test_fuzz(int iters) {
    static struct Core c;
    core_init(&c, RESET_POWER_ON, 1);
    identify(&c, 100);
    static struct Out out[64];
    drain(&c, out, 64);
    static uint16_t sent_crc[65536];
    static uint8_t sent[65536];
    static struct msg_set_zero_t sent_z[65536];
    memset(sent, 0, sizeof sent);
    uint16_t seq = 100;
    uint32_t executed_acks = 0, damaged = 0;
    for (int it = 0; it < iters; it++) {
        uint8_t w[64], line[160];
        uint16_t crc;
        /* Mostly new commands; some retransmits of recent ones (same seq, same bytes, as
         * the host does), which may arrive as duplicates or stale. */
        uint16_t s = (rnd() % 20 == 0) ? (uint16_t)(seq - rnd() % 4) : ++seq;
        if (!sent[s]) {
            sent[s] = 1;
            sent_z[s].channel = (uint8_t)(rnd() % 4);
            sent_z[s].position_steps = (int16_t)(rnd() % 800 - 400);
        }
        uint16_t n = frame(MSG_SET_ZERO, s, &sent_z[s], sizeof sent_z[s], w, &crc);
        sent_crc[s] = crc;
        uint16_t m = 0;
        for (uint16_t i = 0; i < n; i++) {
            uint32_t r = rnd() % 1000;
            if (r < 10) { damaged++; continue; }                         /* drop */
            if (r < 20) { line[m++] = (uint8_t)(w[i] ^ (1u << (rnd() % 8))); damaged++; continue; }
            if (r < 25) { line[m++] = (uint8_t)rnd(); damaged++; }       /* insert garbage */
            line[m++] = w[i];
        }
        feed(&c, line, m);
        core_tick(&c, (uint32_t)it, 0);
        int k = drain(&c, out, 64);
        for (int j = 0; j < k && j < 64; j++) {
            if (out[j].type != MSG_ACK) continue;
            struct msg_ack_t a;
            memcpy(&a, out[j].body, sizeof a);
            CHECK(sent[out[j].seq] && a.cmd_crc == sent_crc[out[j].seq],
                  "ACK for a frame never sent (seq %u)", out[j].seq);
            executed_acks++;
        }
    }
    CHECK(c.cmd_count <= (uint16_t)(seq - 100), "executed more commands than distinct seqs");
    CHECK(c.rx_errors > 0 && damaged > 0, "corruption was exercised");
    printf("ok fuzz %d frames, %u damaged bytes, %u executed, %u rx_errors\n", iters, damaged,
           c.cmd_count, c.rx_errors);
    /* Pure garbage: nothing may execute. */
    uint16_t before = c.cmd_count;
    for (int it = 0; it < iters * 20; it++) core_rx_byte(&c, (uint8_t)((rnd() % 16 == 0) ? 0 : rnd()));
    CHECK(c.cmd_count == before, "garbage executed a command");
    printf("ok garbage %d bytes\n", iters * 20);
}

static void test_rules(void) {
    static struct Core c;
    static struct Out out[64];
    uint8_t w[64];
    core_init(&c, RESET_POWER_ON, 1);
    struct msg_move_t mv = {0, 3, 800};
    feed(&c, w, frame(MSG_MOVE, 5, &mv, sizeof mv, w, NULL));
    int k = drain(&c, out, 64);
    CHECK(k == 1 && out[0].type == MSG_NAK && answer(out, k)->body[1] == ERR_NOT_IDENTIFIED, "no session");
    identify(&c, 10);
    k = drain(&c, out, 64);
    {
        struct msg_identify_reply_t r;
        memcpy(&r, answer(out, k)->body, sizeof r);
        CHECK(answer(out, k)->type == MSG_IDENTIFY_REPLY && r.boot_id == 1, "boot id reported");
    }
    /* The IDENTIFY's own seq is taken: a command with it is stale, never executed. */
    feed(&c, w, frame(MSG_MOVE, 10, &mv, sizeof mv, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_NAK && answer(out, k)->body[1] == ERR_STALE_SEQ &&
              c.cmd_count == 0,
          "seq of the IDENTIFY");
    uint16_t n = frame(MSG_MOVE, 11, &mv, sizeof mv, w, NULL);
    feed(&c, w, n);
    feed(&c, w, n); /* duplicate */
    k = drain(&c, out, 64);
    CHECK(k == 2 && out[0].type == MSG_ACK && out[1].type == MSG_ACK && c.cmd_count == 1,
          "duplicate re-acked, executed once");
    struct msg_move_t far = {0, 401, 800};
    feed(&c, w, frame(MSG_MOVE, 12, &far, sizeof far, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_NAK && answer(out, k)->body[1] == ERR_OUT_OF_RANGE, "out of range");
    feed(&c, w, frame(MSG_MOVE, 9, &mv, sizeof mv, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_NAK && answer(out, k)->body[1] == ERR_STALE_SEQ, "stale");
    feed(&c, w, frame(0x55, 13, &mv, sizeof mv, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_NAK && answer(out, k)->body[1] == ERR_UNKNOWN_MESSAGE, "unknown");
    /* Intact frames of 48 and 49 bytes: the longest a frame may be is answered (BAD_LENGTH
     * for a MOVE), one byte longer is dropped and counted, never answered. */
    for (uint16_t len = PROTO_MAX_FRAME_BYTES; len <= PROTO_MAX_FRAME_BYTES + 1; len++) {
        uint8_t raw[PROTO_MAX_FRAME_BYTES + 1] = {MSG_MOVE, 13, 0};
        uint16_t crc = core_crc16(raw, (uint16_t)(len - 2), 0xFFFF);
        raw[len - 2] = (uint8_t)crc;
        raw[len - 1] = (uint8_t)(crc >> 8);
        uint8_t wire[64];
        uint16_t m = core_cobs_encode(raw, len, wire);
        wire[m++] = 0;
        uint16_t errors = c.rx_errors;
        feed(&c, wire, m);
        k = drain(&c, out, 64);
        if (len == PROTO_MAX_FRAME_BYTES)
            CHECK(answer(out, k)->type == MSG_NAK && answer(out, k)->body[1] == ERR_BAD_LENGTH,
                  "48-byte frame answered");
        else
            CHECK(answer(out, k)->type == 0xFF && c.rx_errors == errors + 1, "49-byte frame dropped");
    }
    /* A STOP is never refused: mask bits 4-7 (no such channels) are ignored. */
    struct msg_stop_t high = {0xF0};
    feed(&c, w, frame(MSG_STOP, 13, &high, sizeof high, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_ACK, "STOP with bits 4-7 acknowledged");
    /* 3 steps at 8 steps/s: the first at once, then every 125 ms. Gray code, one valve
     * changing per step. */
    uint8_t prev = core_valves(&c);
    uint32_t t;
    int changes = 0;
    for (t = 1; t <= 400; t++) {
        core_tick(&c, t, 0);
        uint8_t v = core_valves(&c);
        if (v != prev) {
            uint8_t x = (uint8_t)(v ^ prev);
            CHECK((x & (x - 1)) == 0, "more than one valve changed at once");
            changes++;
            prev = v;
        }
        if (t % 100 == 0) { /* heartbeat every 100 ms */
            feed(&c, w, frame(MSG_HEARTBEAT, 0, NULL, 0, w, NULL));
        }
    }
    CHECK(changes == 3 && c.ch[0].position == 3, "3 steps (got %d, pos %d)", changes,
          c.ch[0].position);
    CHECK(c.faults == 0, "no fault with heartbeats");
    /* Watchdog: silence from t=400 (last frame); trips at 900. */
    for (; t < 899; t++) core_tick(&c, t, 0);
    CHECK(c.faults == 0, "watchdog before 500 ms");
    core_tick(&c, 900, 0);
    CHECK(c.faults & FAULT_WATCHDOG, "watchdog at 500 ms");
    feed(&c, w, frame(MSG_MOVE, 14, &mv, sizeof mv, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_NAK && answer(out, k)->body[1] == ERR_FAULT_LATCHED, "latched");
    /* E-stop: latched; CLEAR refused while low, accepted after release. */
    core_tick(&c, 901, 1);
    feed(&c, w, frame(MSG_CLEAR_FAULTS, 15, NULL, 0, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_NAK && answer(out, k)->body[1] == ERR_ESTOP_ACTIVE, "estop active");
    core_tick(&c, 902, 0);
    CHECK(c.faults & FAULT_ESTOP, "estop latched after release");
    feed(&c, w, frame(MSG_CLEAR_FAULTS, 16, NULL, 0, w, NULL));
    k = drain(&c, out, 64);
    CHECK(answer(out, k)->type == MSG_ACK && c.faults == 0, "cleared");
    printf("ok rules\n");
}

int main(int argc, char **argv) {
    int iters = argc > 1 ? atoi(argv[1]) : 20000;
    test_cobs_crc(iters);
    test_fuzz(iters);
    test_rules();
    printf("PASS\n");
    return 0;
}
