/* Pin map of the Arduino Mega 2560 valve driver: the one place pins are named.
 *
 * Valve bit v (0..7) of core valve state = channel v/2, valve A (even) or B (odd).
 * Channels: 0 rotation, 1 top side pair, 2 bottom side pair, 3 middle.
 * All eight valves sit on PORTA (Mega digital pins 22..29) so one port write updates them
 * together: a phase change of one channel never shows a transient on another.
 */
#ifndef NEEDLED_PINS_H
#define NEEDLED_PINS_H

/* Valve outputs: PORTA bit v drives valve v (digital pin 22 + v), active high. */
#define VALVE_PORT PORTA
#define VALVE_DDR DDRA
/* Mega pin numbers, for the wiring diagram only. */
#define VALVE_ARDUINO_PIN_FIRST 22

/* E-stop input: digital pin 2 = PE4, internal pull-up, normally-closed button to GND:
 * low = run; high (pressed, broken wire, unplugged) = stop. */
#define ESTOP_PORT PORTE
#define ESTOP_DDR DDRE
#define ESTOP_PIN PINE
#define ESTOP_BIT 4
#define ESTOP_ARDUINO_PIN 2

/* Serial: USART0 (the USB-serial bridge, /dev/ttyACM0 on the host). */
#define HOST_BAUD 115200UL

#endif
