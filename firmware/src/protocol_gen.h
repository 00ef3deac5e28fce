/* GENERATED from firmware/protocol.toml by firmware/tools/gen_protocol.py. */
/* Do not edit: edit the table and regenerate (a test checks this file). */
#ifndef NEEDLED_PROTOCOL_GEN_H
#define NEEDLED_PROTOCOL_GEN_H
#include <stdint.h>
#ifdef __cplusplus
#define PROTO_STATIC_ASSERT static_assert
#else
#define PROTO_STATIC_ASSERT _Static_assert
#endif

#define PROTO_VERSION 2u
#define PROTO_TABLE_CRC 0xAA5Du
#define PROTO_FIRMWARE_VERSION 0x0200u
#define PROTO_CHANNELS 4u
#define PROTO_MAX_FRAME_BYTES 48u
#define PROTO_HOST_WATCHDOG_MS 500u
#define PROTO_REPORT_PERIOD_MS 20u
#define PROTO_MAX_RATE_CHZ 3000u
#define PROTO_DEFAULT_RATE_CHZ 800u

/* Start a session: MCU adopts seq as last accepted, answers IDENTIFY_REPLY. */
#define MSG_IDENTIFY 0x01u
#define MSG_IDENTIFY_LEN 2u
#define MSG_IDENTIFY_SEQUENCED 0
struct __attribute__((packed)) msg_identify_t {
    uint16_t host_protocol_version;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_identify_t) == MSG_IDENTIFY_LEN, "IDENTIFY size");

/* Keeps the host watchdog fed; no answer. */
#define MSG_HEARTBEAT 0x02u
#define MSG_HEARTBEAT_LEN 0u
#define MSG_HEARTBEAT_SEQUENCED 0

/* Move one channel to target_steps at rate_chz (0.01 steps/s). */
#define MSG_MOVE 0x10u
#define MSG_MOVE_LEN 5u
#define MSG_MOVE_SEQUENCED 1
struct __attribute__((packed)) msg_move_t {
    uint8_t channel;
    int16_t target_steps;
    uint16_t rate_chz;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_move_t) == MSG_MOVE_LEN, "MOVE size");

/* Stop the channels in channel_mask: finish the current phase, then hold. */
#define MSG_STOP 0x11u
#define MSG_STOP_LEN 1u
#define MSG_STOP_SEQUENCED 1
struct __attribute__((packed)) msg_stop_t {
    uint8_t channel_mask;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_stop_t) == MSG_STOP_LEN, "STOP size");

/* Declare the current position of a stopped channel to be position_steps. */
#define MSG_SET_ZERO 0x12u
#define MSG_SET_ZERO_LEN 3u
#define MSG_SET_ZERO_SEQUENCED 1
struct __attribute__((packed)) msg_set_zero_t {
    uint8_t channel;
    int16_t position_steps;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_set_zero_t) == MSG_SET_ZERO_LEN, "SET_ZERO size");

/* Narrow a channel's allowed setpoint range and maximum step rate. */
#define MSG_SET_LIMITS 0x13u
#define MSG_SET_LIMITS_LEN 7u
#define MSG_SET_LIMITS_SEQUENCED 1
struct __attribute__((packed)) msg_set_limits_t {
    uint8_t channel;
    int16_t min_steps;
    int16_t max_steps;
    uint16_t max_rate_chz;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_set_limits_t) == MSG_SET_LIMITS_LEN, "SET_LIMITS size");

/* Clear latched faults (refused with ESTOP_ACTIVE while the e-stop is pressed). */
#define MSG_CLEAR_FAULTS 0x14u
#define MSG_CLEAR_FAULTS_LEN 0u
#define MSG_CLEAR_FAULTS_SEQUENCED 1

/* Answer to IDENTIFY; seq echoes the IDENTIFY's seq. */
#define MSG_IDENTIFY_REPLY 0x81u
#define MSG_IDENTIFY_REPLY_LEN 15u
#define MSG_IDENTIFY_REPLY_SEQUENCED 0
struct __attribute__((packed)) msg_identify_reply_t {
    uint16_t protocol_version;
    uint16_t table_crc;
    uint16_t firmware_version;
    uint8_t channels;
    uint16_t max_rate_chz;
    uint8_t report_period_ms;
    uint16_t host_watchdog_ms;
    uint8_t reset_cause;
    uint16_t boot_id;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_identify_reply_t) == MSG_IDENTIFY_REPLY_LEN, "IDENTIFY_REPLY size");

/* Sequenced command seq executed; cmd_crc is the CRC of the frame the MCU executed. */
#define MSG_ACK 0x82u
#define MSG_ACK_LEN 3u
#define MSG_ACK_SEQUENCED 0
struct __attribute__((packed)) msg_ack_t {
    uint8_t cmd;
    uint16_t cmd_crc;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_ack_t) == MSG_ACK_LEN, "ACK size");

/* Command seq refused (not executed) with error code. */
#define MSG_NAK 0x83u
#define MSG_NAK_LEN 2u
#define MSG_NAK_SEQUENCED 0
struct __attribute__((packed)) msg_nak_t {
    uint8_t cmd;
    uint8_t error;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_nak_t) == MSG_NAK_LEN, "NAK size");

/* Periodic state report; seq is a report counter. */
#define MSG_STATE 0x84u
#define MSG_STATE_LEN 34u
#define MSG_STATE_SEQUENCED 0
struct __attribute__((packed)) msg_state_t {
    uint32_t uptime_ms;
    uint16_t last_seq;
    uint16_t cmd_count;
    uint16_t rx_errors;
    uint8_t faults;
    uint8_t moving_mask;
    uint8_t stop_reason;
    uint8_t valves;
    int16_t position_steps[4];
    int16_t target_steps[4];
    uint16_t boot_id;
    uint16_t tx_dropped;
};
PROTO_STATIC_ASSERT(sizeof(struct msg_state_t) == MSG_STATE_LEN, "STATE size");

#define ERR_NONE 0x00u
#define ERR_UNKNOWN_MESSAGE 0x01u
#define ERR_BAD_LENGTH 0x02u
#define ERR_NOT_IDENTIFIED 0x03u
#define ERR_STALE_SEQ 0x04u
#define ERR_BAD_CHANNEL 0x05u
#define ERR_OUT_OF_RANGE 0x06u
#define ERR_RATE_TOO_HIGH 0x07u
#define ERR_FAULT_LATCHED 0x08u
#define ERR_BUSY 0x09u
#define ERR_ESTOP_ACTIVE 0x0Au
#define ERR_BAD_VERSION 0x0Bu
#define ERR_BAD_LIMITS 0x0Cu

#define FAULT_ESTOP 0x01u
#define FAULT_WATCHDOG 0x02u

#define STOP_REASON_NONE 0x00u
#define STOP_REASON_REACHED 0x01u
#define STOP_REASON_STOP_COMMAND 0x02u
#define STOP_REASON_WATCHDOG 0x03u
#define STOP_REASON_ESTOP 0x04u

#define RESET_POWER_ON 0x01u
#define RESET_EXTERNAL 0x02u
#define RESET_BROWN_OUT 0x04u
#define RESET_WATCHDOG 0x08u
#define RESET_JTAG 0x10u

#endif
