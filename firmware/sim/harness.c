/* simavr harness: runs the ATmega2560 ELF at wall-clock speed with USART0 on a pty.
 *
 * Usage: harness FIRMWARE.elf
 * stdout: "PTY <path>" once the pty exists (the host connects there, exactly as to
 *         /dev/ttyACM0), then "V <sim_ms> <valves hex>" on every valve-port change.
 * stdin:  "estop 1" (press: the normally-closed button opens, the pull-up takes the input
 *         high), "estop 0" (release: input low), "reset" (MCU reset,
 *         as a brown-out would), "quit".
 * The simulation is throttled to real time so the firmware's watchdogs and step rates
 * are real; simavr alone would run several times faster.
 */
#define _GNU_SOURCE
#include <pthread.h>
#include <signal.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "parts/uart_pty.h"

static atomic_int want_estop = 0;   /* 1 = pressed = input high */
static atomic_int want_reset = 0;
static atomic_int want_quit = 0;
static avr_t *avr;

static double wall_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void on_valves(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    printf("V %llu %02x\n", (unsigned long long)(avr->cycle / (avr->frequency / 1000)),
           value & 0xFF);
    fflush(stdout);
}

static void *stdin_thread(void *arg) {
    (void)arg;
    char line[64];
    while (fgets(line, sizeof line, stdin)) {
        if (!strncmp(line, "estop 1", 7)) want_estop = 1;
        else if (!strncmp(line, "estop 0", 7)) want_estop = 0;
        else if (!strncmp(line, "reset", 5)) want_reset = 1;
        else if (!strncmp(line, "quit", 4)) break;
    }
    want_quit = 1; /* stdin closed: the test that owns us is gone */
    return NULL;
}

/* Drive the e-stop pin from outside. simavr's pull-up emulation would otherwise pull an
 * input high whenever the firmware writes its PORT bit, hiding a button held low, so the
 * external level is declared with SET_EXTERNAL as well as raised. */
static void set_estop_line(avr_t *avr, avr_irq_t *estop, int high) {
    avr_ioport_external_t ext = {.name = 'E', .mask = 1u << 4, .value = high ? 1u << 4 : 0};
    avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('E'), &ext);
    avr_raise_irq(estop, high ? 1 : 0);
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s firmware.elf\n", argv[0]);
        return 2;
    }
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "cannot read %s\n", argv[1]);
        return 1;
    }
    strcpy(fw.mmcu, "atmega2560");
    fw.frequency = 16000000;
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) return 1;
    avr_init(avr);
    avr_load_firmware(avr, &fw);

    uart_pty_t pty;
    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');

    avr_irq_t *estop = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('E'), 4);
    set_estop_line(avr, estop, 0); /* released normally-closed button: the line is held low */
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('A'), IOPORT_IRQ_PIN_ALL),
                            on_valves, NULL);

    printf("PTY %s\n", pty.port[0].slavename);
    fflush(stdout);
    pthread_t th;
    pthread_create(&th, NULL, stdin_thread, NULL);

    int estop_level = 0;
    double t0 = wall_s();
    uint64_t c0 = avr->cycle;
    const uint64_t slice = avr->frequency / 2000; /* check the clock every 0.5 ms */
    while (!want_quit) {
        uint64_t until = avr->cycle + slice;
        while (avr->cycle < until) {
            int st = avr_run(avr);
            if (st == cpu_Done || st == cpu_Crashed) {
                fprintf(stderr, "avr stopped: state %d\n", st);
                return 1;
            }
        }
        if (want_estop != estop_level) {
            estop_level = want_estop;
            set_estop_line(avr, estop, estop_level);
        }
        if (want_reset) {
            want_reset = 0;
            avr_reset(avr);
            set_estop_line(avr, estop, estop_level);
        }
        double ahead = (double)(avr->cycle - c0) / avr->frequency - (wall_s() - t0);
        if (ahead > 0.0005) {
            struct timespec ts = {0, (long)(ahead * 1e9)};
            nanosleep(&ts, NULL);
        } else if (ahead < -0.05) {
            /* Fell behind (machine busy): do not race to catch up, which would compress
             * firmware time; resynchronise instead. */
            t0 = wall_s();
            c0 = avr->cycle;
        }
    }
    uart_pty_stop(&pty);
    return 0;
}
