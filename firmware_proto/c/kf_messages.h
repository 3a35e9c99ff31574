/* GENERATED from firmware_proto/messages.py by `python -m firmware_proto.generate`.
 * Do not edit: change the table and regenerate (that also changes the version). */

#ifndef KF_MESSAGES_H
#define KF_MESSAGES_H

#include <stdint.h>
#include <string.h>

#define KF_PROTOCOL_VERSION 0xB43Eu
#define KF_HEADER_SIZE 6u
#define KF_MAX_PAYLOAD 401u
#define KF_MAX_FRAME 409u
#define KF_MAX_ENCODED 411u

#define KF_MSG_HELLO 0x01u
#define KF_MSG_INFO 0x02u
#define KF_MSG_SAMPLE 0x10u
#define KF_MSG_SYNC_REQ 0x20u
#define KF_MSG_SYNC_RESP 0x21u
#define KF_MSG_CONFIG 0x30u
#define KF_MSG_ACK 0x31u
#define KF_MSG_NACK 0x32u
#define KF_MSG_STATUS 0x40u
#define KF_MSG_ERROR 0x4Fu

/* HELLO (host->node): Ask the node to introduce itself; it answers INFO. */
typedef struct {
    uint16_t host_version;
} kf_hello_t;
/* Writes the payload to p (room for 2 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_hello(const kf_hello_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_hello(const uint8_t *p, size_t n, kf_hello_t *m);

/* INFO (node->host): Node identity, chip and scales. Sent in reply to HELLO, at every boot (unsolicited) and after every accepted CONFIG (the scales may have changed). */
typedef struct {
    uint32_t serial;
    uint8_t fw_major;
    uint8_t fw_minor;
    uint8_t fw_patch;
    uint16_t boot_count;
    char chip[16];
    float acc_fs_g;
    float gyro_fs_dps;
    float acc_scale;
    float gyro_scale;
    float mag_scale;
    float temp_scale;
    float temp_offset;
    float odr_hz;
    uint8_t samples_per_frame;
    uint8_t streaming;
} kf_info_t;
/* Writes the payload to p (room for 59 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_info(const kf_info_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_info(const uint8_t *p, size_t n, kf_info_t *m);

typedef struct {
    uint32_t t_us;
    int16_t ax;
    int16_t ay;
    int16_t az;
    int16_t gx;
    int16_t gy;
    int16_t gz;
    int16_t mx;
    int16_t my;
    int16_t mz;
    int16_t temp;
    uint8_t flags;
} kf_sample_rec_t;
#define KF_SAMPLE_MAX_SAMPLES 16u
/* SAMPLE (node->host): Raw samples, oldest first. */
typedef struct {
    uint8_t n_samples;
    kf_sample_rec_t samples[16];
} kf_sample_t;
/* Writes the payload to p (room for 401 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_sample(const kf_sample_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_sample(const uint8_t *p, size_t n, kf_sample_t *m);

/* SYNC_REQ (host->node): Time-sync request; the node answers SYNC_RESP at once. */
typedef struct {
    uint64_t host_t1_ns;
} kf_sync_req_t;
/* Writes the payload to p (room for 8 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_sync_req(const kf_sync_req_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_sync_req(const uint8_t *p, size_t n, kf_sync_req_t *m);

/* SYNC_RESP (node->host): Time-sync response (NTP-style four timestamps with the host's receive time). */
typedef struct {
    uint64_t host_t1_ns;
    uint32_t node_t2_us;
    uint32_t node_t3_us;
} kf_sync_resp_t;
/* Writes the payload to p (room for 16 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_sync_resp(const kf_sync_resp_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_sync_resp(const uint8_t *p, size_t n, kf_sync_resp_t *m);

/* CONFIG (host->node): Configure and start/stop. Answered by ACK then INFO, or by NACK. */
typedef struct {
    uint16_t odr_hz;
    uint8_t acc_fs_g;
    uint16_t gyro_fs_dps;
    uint8_t samples_per_frame;
    uint8_t streaming;
} kf_config_t;
/* Writes the payload to p (room for 7 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_config(const kf_config_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_config(const uint8_t *p, size_t n, kf_config_t *m);

/* ACK (node->host): Command accepted. */
typedef struct {
    uint16_t ack_seq;
    uint8_t ack_type;
} kf_ack_t;
/* Writes the payload to p (room for 3 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_ack(const kf_ack_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_ack(const uint8_t *p, size_t n, kf_ack_t *m);

/* NACK (node->host): Command refused. */
typedef struct {
    uint16_t ack_seq;
    uint8_t ack_type;
    uint8_t reason;
    char detail[24];
} kf_nack_t;
/* Writes the payload to p (room for 28 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_nack(const kf_nack_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_nack(const uint8_t *p, size_t n, kf_nack_t *m);

/* STATUS (node->host): Health counters, sent at 1 Hz while connected. */
typedef struct {
    uint32_t uptime_ms;
    uint32_t dropped_samples;
    uint32_t crc_errors;
    uint32_t rx_frames;
    uint16_t battery_mv;
    uint8_t battery_pct;
} kf_status_t;
/* Writes the payload to p (room for 19 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_status(const kf_status_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_status(const uint8_t *p, size_t n, kf_status_t *m);

/* ERROR (node->host): Something went wrong on the node. */
typedef struct {
    uint16_t code;
    char text[32];
} kf_error_t;
/* Writes the payload to p (room for 34 bytes); returns its length, 0 if the record count is out of range. */
size_t kf_pack_error(const kf_error_t *m, uint8_t *p);
/* Returns 0, or KF_ERR_PAYLOAD when n does not fit the layout. */
int kf_unpack_error(const uint8_t *p, size_t n, kf_error_t *m);

/* Dispatch on the message type: msg points to the matching kf_<name>_t. */
size_t kf_pack(uint8_t type, const void *msg, uint8_t *p);
int kf_unpack(uint8_t type, const uint8_t *p, size_t n, void *msg);
/* Size of the kf_<name>_t struct of a type, 0 for an unknown type. */
size_t kf_msg_struct_size(uint8_t type);

#endif
