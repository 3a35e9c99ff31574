/* GENERATED from firmware_proto/messages.py by `python -m firmware_proto.generate`.
 * Do not edit: change the table and regenerate (that also changes the version). */

#ifndef KF_MESSAGES_DESC_H
#define KF_MESSAGES_DESC_H

#include <stddef.h>
#include "kf_messages.h"

enum kf_kind { KF_U8, KF_U16, KF_U32, KF_U64, KF_I16, KF_F32, KF_STR };
typedef struct {
    const char *name; int kind; size_t offset; size_t size;
} kf_field_desc_t;
typedef struct {
    uint8_t type; const char *name;
    const kf_field_desc_t *fields; size_t n_fields;
    const kf_field_desc_t *rec_fields; size_t n_rec_fields;
    size_t count_offset; size_t recs_offset; size_t rec_size; size_t max_count;
} kf_msg_desc_t;

static const kf_field_desc_t kf_hello_fields[] = {
    {"host_version", KF_U16, offsetof(kf_hello_t, host_version), 2u},
};
static const kf_field_desc_t kf_info_fields[] = {
    {"serial", KF_U32, offsetof(kf_info_t, serial), 4u},
    {"fw_major", KF_U8, offsetof(kf_info_t, fw_major), 1u},
    {"fw_minor", KF_U8, offsetof(kf_info_t, fw_minor), 1u},
    {"fw_patch", KF_U8, offsetof(kf_info_t, fw_patch), 1u},
    {"boot_count", KF_U16, offsetof(kf_info_t, boot_count), 2u},
    {"chip", KF_STR, offsetof(kf_info_t, chip), 16u},
    {"acc_fs_g", KF_F32, offsetof(kf_info_t, acc_fs_g), 4u},
    {"gyro_fs_dps", KF_F32, offsetof(kf_info_t, gyro_fs_dps), 4u},
    {"acc_scale", KF_F32, offsetof(kf_info_t, acc_scale), 4u},
    {"gyro_scale", KF_F32, offsetof(kf_info_t, gyro_scale), 4u},
    {"mag_scale", KF_F32, offsetof(kf_info_t, mag_scale), 4u},
    {"temp_scale", KF_F32, offsetof(kf_info_t, temp_scale), 4u},
    {"temp_offset", KF_F32, offsetof(kf_info_t, temp_offset), 4u},
    {"odr_hz", KF_F32, offsetof(kf_info_t, odr_hz), 4u},
    {"samples_per_frame", KF_U8, offsetof(kf_info_t, samples_per_frame), 1u},
    {"streaming", KF_U8, offsetof(kf_info_t, streaming), 1u},
};
static const kf_field_desc_t kf_sample_fields[] = {
    {"", KF_U8, 0u, 0u},
};
static const kf_field_desc_t kf_sample_rec_fields[] = {
    {"t_us", KF_U32, offsetof(kf_sample_rec_t, t_us), 4u},
    {"ax", KF_I16, offsetof(kf_sample_rec_t, ax), 2u},
    {"ay", KF_I16, offsetof(kf_sample_rec_t, ay), 2u},
    {"az", KF_I16, offsetof(kf_sample_rec_t, az), 2u},
    {"gx", KF_I16, offsetof(kf_sample_rec_t, gx), 2u},
    {"gy", KF_I16, offsetof(kf_sample_rec_t, gy), 2u},
    {"gz", KF_I16, offsetof(kf_sample_rec_t, gz), 2u},
    {"mx", KF_I16, offsetof(kf_sample_rec_t, mx), 2u},
    {"my", KF_I16, offsetof(kf_sample_rec_t, my), 2u},
    {"mz", KF_I16, offsetof(kf_sample_rec_t, mz), 2u},
    {"temp", KF_I16, offsetof(kf_sample_rec_t, temp), 2u},
    {"flags", KF_U8, offsetof(kf_sample_rec_t, flags), 1u},
};
static const kf_field_desc_t kf_sync_req_fields[] = {
    {"host_t1_ns", KF_U64, offsetof(kf_sync_req_t, host_t1_ns), 8u},
};
static const kf_field_desc_t kf_sync_resp_fields[] = {
    {"host_t1_ns", KF_U64, offsetof(kf_sync_resp_t, host_t1_ns), 8u},
    {"node_t2_us", KF_U32, offsetof(kf_sync_resp_t, node_t2_us), 4u},
    {"node_t3_us", KF_U32, offsetof(kf_sync_resp_t, node_t3_us), 4u},
};
static const kf_field_desc_t kf_config_fields[] = {
    {"odr_hz", KF_U16, offsetof(kf_config_t, odr_hz), 2u},
    {"acc_fs_g", KF_U8, offsetof(kf_config_t, acc_fs_g), 1u},
    {"gyro_fs_dps", KF_U16, offsetof(kf_config_t, gyro_fs_dps), 2u},
    {"samples_per_frame", KF_U8, offsetof(kf_config_t, samples_per_frame), 1u},
    {"streaming", KF_U8, offsetof(kf_config_t, streaming), 1u},
};
static const kf_field_desc_t kf_ack_fields[] = {
    {"ack_seq", KF_U16, offsetof(kf_ack_t, ack_seq), 2u},
    {"ack_type", KF_U8, offsetof(kf_ack_t, ack_type), 1u},
};
static const kf_field_desc_t kf_nack_fields[] = {
    {"ack_seq", KF_U16, offsetof(kf_nack_t, ack_seq), 2u},
    {"ack_type", KF_U8, offsetof(kf_nack_t, ack_type), 1u},
    {"reason", KF_U8, offsetof(kf_nack_t, reason), 1u},
    {"detail", KF_STR, offsetof(kf_nack_t, detail), 24u},
};
static const kf_field_desc_t kf_status_fields[] = {
    {"uptime_ms", KF_U32, offsetof(kf_status_t, uptime_ms), 4u},
    {"dropped_samples", KF_U32, offsetof(kf_status_t, dropped_samples), 4u},
    {"crc_errors", KF_U32, offsetof(kf_status_t, crc_errors), 4u},
    {"rx_frames", KF_U32, offsetof(kf_status_t, rx_frames), 4u},
    {"battery_mv", KF_U16, offsetof(kf_status_t, battery_mv), 2u},
    {"battery_pct", KF_U8, offsetof(kf_status_t, battery_pct), 1u},
};
static const kf_field_desc_t kf_error_fields[] = {
    {"code", KF_U16, offsetof(kf_error_t, code), 2u},
    {"text", KF_STR, offsetof(kf_error_t, text), 32u},
};
static const kf_msg_desc_t kf_msg_descs[] = {
    {KF_MSG_HELLO, "HELLO", kf_hello_fields, 1u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_INFO, "INFO", kf_info_fields, 16u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_SAMPLE, "SAMPLE", kf_sample_fields, 0u, kf_sample_rec_fields, 12u, offsetof(kf_sample_t, n_samples), offsetof(kf_sample_t, samples), sizeof(kf_sample_rec_t), 16u},
    {KF_MSG_SYNC_REQ, "SYNC_REQ", kf_sync_req_fields, 1u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_SYNC_RESP, "SYNC_RESP", kf_sync_resp_fields, 3u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_CONFIG, "CONFIG", kf_config_fields, 5u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_ACK, "ACK", kf_ack_fields, 2u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_NACK, "NACK", kf_nack_fields, 4u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_STATUS, "STATUS", kf_status_fields, 6u, NULL, 0u, 0u, 0u, 0u, 0u},
    {KF_MSG_ERROR, "ERROR", kf_error_fields, 2u, NULL, 0u, 0u, 0u, 0u, 0u},
};
#define KF_N_MSG_DESCS 10u

#endif
