/* Host build of the firmware core on a pseudo-terminal: the same core.cpp as the Mega,
 * with a POSIX clock instead of Timer1 and a pty instead of USART0 (no baud pacing).
 * Same interface as the simavr harness: stdout "PTY <path>", then "V <ms> <valves hex>";
 * stdin "estop 1" / "estop 0" / "reset" / "quit". A fallback target where simavr is absent. */
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "core.h"

static uint32_t now_ms(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)(ts.tv_sec * 1000ull + ts.tv_nsec / 1000000ull);
}

int main(void) {
    int master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) || unlockpt(master)) return 1;
    const char *name = ptsname(master);
    int slave = open(name, O_RDWR | O_NOCTTY); /* kept open: no EIO while the host reopens */
    struct termios tio;
    tcgetattr(slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);
    fcntl(master, F_SETFL, O_NONBLOCK);
    printf("PTY %s\n", name);
    fflush(stdout);

    static struct Core core;
    /* The AVR build's EEPROM boot counter, kept here for this process's lifetime. */
    uint16_t boot_id = 1;
    core_init(&core, RESET_POWER_ON, boot_id);
    uint32_t t0 = now_ms(), done = 0;
    int estop = 0;
    uint8_t valves = core_valves(&core);
    char line[64];
    size_t line_len = 0;
    for (;;) {
        struct pollfd fds[2] = {{master, POLLIN, 0}, {0, POLLIN, 0}};
        poll(fds, 2, 1);
        if (fds[0].revents & POLLIN) {
            uint8_t buf[256];
            ssize_t n = read(master, buf, sizeof buf);
            for (ssize_t i = 0; i < n; i++) core_rx_byte(&core, buf[i]);
        }
        if (fds[1].revents & (POLLIN | POLLHUP)) {
            char ch;
            if (read(0, &ch, 1) != 1) return 0; /* owner gone */
            if (ch != '\n' && line_len < sizeof line - 1) {
                line[line_len++] = ch;
            } else {
                line[line_len] = 0;
                line_len = 0;
                if (!strcmp(line, "estop 1")) estop = 1;
                else if (!strcmp(line, "estop 0")) estop = 0;
                else if (!strcmp(line, "reset")) {
                    core_init(&core, RESET_EXTERNAL, ++boot_id);
                    t0 = now_ms();
                    done = 0;
                } else if (!strcmp(line, "quit")) return 0;
            }
        }
        uint32_t now = now_ms() - t0;
        while (done != now) core_tick(&core, ++done, (uint8_t)estop);
        if (core_valves(&core) != valves) {
            valves = core_valves(&core);
            printf("V %u %02x\n", done, valves);
            fflush(stdout);
        }
        uint8_t out[CORE_TX_SIZE];
        uint16_t n = 0;
        while (core_tx_pending(&core)) out[n++] = core_tx_pop(&core);
        if (n && write(master, out, n) < 0) { /* nobody reading: dropped, as on a UART */
        }
    }
}
