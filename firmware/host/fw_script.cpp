/* The firmware core driven by a script, for the byte-for-byte comparison with its Python
 * port (needled/sim/mcu_logic.py, which runs as the simulated MCU): no clock and no port,
 * so a run is a pure function of its script.
 *
 * stdin, one command per line:
 *   init <reset_cause> <boot_id>  core_init
 *   rx <hex bytes>                core_rx_byte for each byte
 *   ticks <from_ms> <to_ms> <e>   core_tick for every ms from..to, e-stop level e
 * stdout, after each command: "v <ms> <valves hex>" for every valve change during it, then
 * "tx <hex>" with the bytes it queued for the host ("tx -" when none).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "core.h"

static struct Core core;
/* What the UART sent during the current command: drained every millisecond, as the Mega's
 * USART (11.5 bytes/ms at 115200 baud) keeps the 256-byte ring far from full. */
static uint8_t sent[1 << 20];
static size_t n_sent;

static void uart(void) {
    while (core_tx_pending(&core) && n_sent < sizeof sent) sent[n_sent++] = core_tx_pop(&core);
}

static void drain(void) {
    uart();
    if (!n_sent) {
        puts("tx -");
        return;
    }
    fputs("tx ", stdout);
    for (size_t i = 0; i < n_sent; i++) printf("%02x", sent[i]);
    putchar('\n');
    n_sent = 0;
}

static int hexval(char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    return -1;
}

int main(void) {
    static char line[1 << 16];
    core_init(&core, RESET_POWER_ON, 0);
    while (fgets(line, sizeof line, stdin)) {
        if (!strncmp(line, "init ", 5)) {
            n_sent = 0; /* a reset loses what the UART had not sent */
            char *end;
            uint8_t cause = (uint8_t)strtoul(line + 5, &end, 0);
            core_init(&core, cause, (uint16_t)strtoul(end, NULL, 0));
        } else if (!strncmp(line, "rx ", 3)) {
            for (const char *p = line + 3; hexval(p[0]) >= 0 && hexval(p[1]) >= 0; p += 2)
                core_rx_byte(&core, (uint8_t)(hexval(p[0]) * 16 + hexval(p[1])));
        } else if (!strncmp(line, "ticks ", 6)) {
            unsigned long from, to;
            int estop;
            if (sscanf(line + 6, "%lu %lu %d", &from, &to, &estop) != 3) return 2;
            uint8_t valves = core_valves(&core);
            for (unsigned long ms = from; ms <= to; ms++) {
                core_tick(&core, (uint32_t)ms, (uint8_t)estop);
                uart();
                uint8_t now = core_valves(&core);
                if (now != valves) printf("v %lu %02x\n", ms, now);
                valves = now;
            }
        } else {
            return 2;
        }
        drain();
    }
    return 0;
}
