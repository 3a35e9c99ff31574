/* GENERATED from firmware_proto/messages.py by `python -m firmware_proto.generate`.
 * Do not edit: change the table and regenerate (that also changes the version). */

#include "kf_messages.h"

#include "kf_proto.h"

size_t kf_pack_hello(const kf_hello_t *m, uint8_t *p)
{
    kf_put_u16(p + 0, m->host_version);
    return 2u;
}

int kf_unpack_hello(const uint8_t *p, size_t n, kf_hello_t *m)
{
    if (n != 2u) return KF_ERR_PAYLOAD;
    m->host_version = kf_get_u16(p + 0);
    return 0;
}

size_t kf_pack_info(const kf_info_t *m, uint8_t *p)
{
    kf_put_u32(p + 0, m->serial);
    kf_put_u8(p + 4, m->fw_major);
    kf_put_u8(p + 5, m->fw_minor);
    kf_put_u8(p + 6, m->fw_patch);
    kf_put_u16(p + 7, m->boot_count);
    memcpy(p + 9, m->chip, 16u);
    kf_put_f32(p + 25, m->acc_fs_g);
    kf_put_f32(p + 29, m->gyro_fs_dps);
    kf_put_f32(p + 33, m->acc_scale);
    kf_put_f32(p + 37, m->gyro_scale);
    kf_put_f32(p + 41, m->mag_scale);
    kf_put_f32(p + 45, m->temp_scale);
    kf_put_f32(p + 49, m->temp_offset);
    kf_put_f32(p + 53, m->odr_hz);
    kf_put_u8(p + 57, m->samples_per_frame);
    kf_put_u8(p + 58, m->streaming);
    return 59u;
}

int kf_unpack_info(const uint8_t *p, size_t n, kf_info_t *m)
{
    if (n != 59u) return KF_ERR_PAYLOAD;
    m->serial = kf_get_u32(p + 0);
    m->fw_major = kf_get_u8(p + 4);
    m->fw_minor = kf_get_u8(p + 5);
    m->fw_patch = kf_get_u8(p + 6);
    m->boot_count = kf_get_u16(p + 7);
    memcpy(m->chip, p + 9, 16u);
    m->acc_fs_g = kf_get_f32(p + 25);
    m->gyro_fs_dps = kf_get_f32(p + 29);
    m->acc_scale = kf_get_f32(p + 33);
    m->gyro_scale = kf_get_f32(p + 37);
    m->mag_scale = kf_get_f32(p + 41);
    m->temp_scale = kf_get_f32(p + 45);
    m->temp_offset = kf_get_f32(p + 49);
    m->odr_hz = kf_get_f32(p + 53);
    m->samples_per_frame = kf_get_u8(p + 57);
    m->streaming = kf_get_u8(p + 58);
    return 0;
}

size_t kf_pack_sample(const kf_sample_t *m, uint8_t *p)
{
    size_t i, o;
    if (m->n_samples < 1u || m->n_samples > 16u) return 0;
    p[0] = m->n_samples;
    for (i = 0; i < m->n_samples; i++) {
        const kf_sample_rec_t *r = &m->samples[i];
        o = 1u + i * 25u;
        kf_put_u32(p + o + 0, r->t_us);
        kf_put_u16(p + o + 4, (uint16_t)r->ax);
        kf_put_u16(p + o + 6, (uint16_t)r->ay);
        kf_put_u16(p + o + 8, (uint16_t)r->az);
        kf_put_u16(p + o + 10, (uint16_t)r->gx);
        kf_put_u16(p + o + 12, (uint16_t)r->gy);
        kf_put_u16(p + o + 14, (uint16_t)r->gz);
        kf_put_u16(p + o + 16, (uint16_t)r->mx);
        kf_put_u16(p + o + 18, (uint16_t)r->my);
        kf_put_u16(p + o + 20, (uint16_t)r->mz);
        kf_put_u16(p + o + 22, (uint16_t)r->temp);
        kf_put_u8(p + o + 24, r->flags);
    }
    return 1u + (size_t)m->n_samples * 25u;
}

int kf_unpack_sample(const uint8_t *p, size_t n, kf_sample_t *m)
{
    size_t i, o, count;
    if (n < 1u) return KF_ERR_PAYLOAD;
    count = p[0];
    if (count < 1u || count > 16u || n != 1u + count * 25u) return KF_ERR_PAYLOAD;
    m->n_samples = (uint8_t)count;
    for (i = 0; i < count; i++) {
        kf_sample_rec_t *r = &m->samples[i];
        o = 1u + i * 25u;
        r->t_us = kf_get_u32(p + o + 0);
        r->ax = (int16_t)kf_get_u16(p + o + 4);
        r->ay = (int16_t)kf_get_u16(p + o + 6);
        r->az = (int16_t)kf_get_u16(p + o + 8);
        r->gx = (int16_t)kf_get_u16(p + o + 10);
        r->gy = (int16_t)kf_get_u16(p + o + 12);
        r->gz = (int16_t)kf_get_u16(p + o + 14);
        r->mx = (int16_t)kf_get_u16(p + o + 16);
        r->my = (int16_t)kf_get_u16(p + o + 18);
        r->mz = (int16_t)kf_get_u16(p + o + 20);
        r->temp = (int16_t)kf_get_u16(p + o + 22);
        r->flags = kf_get_u8(p + o + 24);
    }
    return 0;
}

size_t kf_pack_sync_req(const kf_sync_req_t *m, uint8_t *p)
{
    kf_put_u64(p + 0, m->host_t1_ns);
    return 8u;
}

int kf_unpack_sync_req(const uint8_t *p, size_t n, kf_sync_req_t *m)
{
    if (n != 8u) return KF_ERR_PAYLOAD;
    m->host_t1_ns = kf_get_u64(p + 0);
    return 0;
}

size_t kf_pack_sync_resp(const kf_sync_resp_t *m, uint8_t *p)
{
    kf_put_u64(p + 0, m->host_t1_ns);
    kf_put_u32(p + 8, m->node_t2_us);
    kf_put_u32(p + 12, m->node_t3_us);
    return 16u;
}

int kf_unpack_sync_resp(const uint8_t *p, size_t n, kf_sync_resp_t *m)
{
    if (n != 16u) return KF_ERR_PAYLOAD;
    m->host_t1_ns = kf_get_u64(p + 0);
    m->node_t2_us = kf_get_u32(p + 8);
    m->node_t3_us = kf_get_u32(p + 12);
    return 0;
}

size_t kf_pack_config(const kf_config_t *m, uint8_t *p)
{
    kf_put_u16(p + 0, m->odr_hz);
    kf_put_u8(p + 2, m->acc_fs_g);
    kf_put_u16(p + 3, m->gyro_fs_dps);
    kf_put_u8(p + 5, m->samples_per_frame);
    kf_put_u8(p + 6, m->streaming);
    return 7u;
}

int kf_unpack_config(const uint8_t *p, size_t n, kf_config_t *m)
{
    if (n != 7u) return KF_ERR_PAYLOAD;
    m->odr_hz = kf_get_u16(p + 0);
    m->acc_fs_g = kf_get_u8(p + 2);
    m->gyro_fs_dps = kf_get_u16(p + 3);
    m->samples_per_frame = kf_get_u8(p + 5);
    m->streaming = kf_get_u8(p + 6);
    return 0;
}

size_t kf_pack_ack(const kf_ack_t *m, uint8_t *p)
{
    kf_put_u16(p + 0, m->ack_seq);
    kf_put_u8(p + 2, m->ack_type);
    return 3u;
}

int kf_unpack_ack(const uint8_t *p, size_t n, kf_ack_t *m)
{
    if (n != 3u) return KF_ERR_PAYLOAD;
    m->ack_seq = kf_get_u16(p + 0);
    m->ack_type = kf_get_u8(p + 2);
    return 0;
}

size_t kf_pack_nack(const kf_nack_t *m, uint8_t *p)
{
    kf_put_u16(p + 0, m->ack_seq);
    kf_put_u8(p + 2, m->ack_type);
    kf_put_u8(p + 3, m->reason);
    memcpy(p + 4, m->detail, 24u);
    return 28u;
}

int kf_unpack_nack(const uint8_t *p, size_t n, kf_nack_t *m)
{
    if (n != 28u) return KF_ERR_PAYLOAD;
    m->ack_seq = kf_get_u16(p + 0);
    m->ack_type = kf_get_u8(p + 2);
    m->reason = kf_get_u8(p + 3);
    memcpy(m->detail, p + 4, 24u);
    return 0;
}

size_t kf_pack_status(const kf_status_t *m, uint8_t *p)
{
    kf_put_u32(p + 0, m->uptime_ms);
    kf_put_u32(p + 4, m->dropped_samples);
    kf_put_u32(p + 8, m->crc_errors);
    kf_put_u32(p + 12, m->rx_frames);
    kf_put_u16(p + 16, m->battery_mv);
    kf_put_u8(p + 18, m->battery_pct);
    return 19u;
}

int kf_unpack_status(const uint8_t *p, size_t n, kf_status_t *m)
{
    if (n != 19u) return KF_ERR_PAYLOAD;
    m->uptime_ms = kf_get_u32(p + 0);
    m->dropped_samples = kf_get_u32(p + 4);
    m->crc_errors = kf_get_u32(p + 8);
    m->rx_frames = kf_get_u32(p + 12);
    m->battery_mv = kf_get_u16(p + 16);
    m->battery_pct = kf_get_u8(p + 18);
    return 0;
}

size_t kf_pack_error(const kf_error_t *m, uint8_t *p)
{
    kf_put_u16(p + 0, m->code);
    memcpy(p + 2, m->text, 32u);
    return 34u;
}

int kf_unpack_error(const uint8_t *p, size_t n, kf_error_t *m)
{
    if (n != 34u) return KF_ERR_PAYLOAD;
    m->code = kf_get_u16(p + 0);
    memcpy(m->text, p + 2, 32u);
    return 0;
}

size_t kf_pack(uint8_t type, const void *msg, uint8_t *p)
{
    switch (type) {
    case KF_MSG_HELLO: return kf_pack_hello((const kf_hello_t *)msg, p);
    case KF_MSG_INFO: return kf_pack_info((const kf_info_t *)msg, p);
    case KF_MSG_SAMPLE: return kf_pack_sample((const kf_sample_t *)msg, p);
    case KF_MSG_SYNC_REQ: return kf_pack_sync_req((const kf_sync_req_t *)msg, p);
    case KF_MSG_SYNC_RESP: return kf_pack_sync_resp((const kf_sync_resp_t *)msg, p);
    case KF_MSG_CONFIG: return kf_pack_config((const kf_config_t *)msg, p);
    case KF_MSG_ACK: return kf_pack_ack((const kf_ack_t *)msg, p);
    case KF_MSG_NACK: return kf_pack_nack((const kf_nack_t *)msg, p);
    case KF_MSG_STATUS: return kf_pack_status((const kf_status_t *)msg, p);
    case KF_MSG_ERROR: return kf_pack_error((const kf_error_t *)msg, p);
    default: return 0;
    }
}

int kf_unpack(uint8_t type, const uint8_t *p, size_t n, void *msg)
{
    switch (type) {
    case KF_MSG_HELLO: return kf_unpack_hello(p, n, (kf_hello_t *)msg);
    case KF_MSG_INFO: return kf_unpack_info(p, n, (kf_info_t *)msg);
    case KF_MSG_SAMPLE: return kf_unpack_sample(p, n, (kf_sample_t *)msg);
    case KF_MSG_SYNC_REQ: return kf_unpack_sync_req(p, n, (kf_sync_req_t *)msg);
    case KF_MSG_SYNC_RESP: return kf_unpack_sync_resp(p, n, (kf_sync_resp_t *)msg);
    case KF_MSG_CONFIG: return kf_unpack_config(p, n, (kf_config_t *)msg);
    case KF_MSG_ACK: return kf_unpack_ack(p, n, (kf_ack_t *)msg);
    case KF_MSG_NACK: return kf_unpack_nack(p, n, (kf_nack_t *)msg);
    case KF_MSG_STATUS: return kf_unpack_status(p, n, (kf_status_t *)msg);
    case KF_MSG_ERROR: return kf_unpack_error(p, n, (kf_error_t *)msg);
    default: return KF_ERR_UNKNOWN_TYPE;
    }
}

size_t kf_msg_struct_size(uint8_t type)
{
    switch (type) {
    case KF_MSG_HELLO: return sizeof(kf_hello_t);
    case KF_MSG_INFO: return sizeof(kf_info_t);
    case KF_MSG_SAMPLE: return sizeof(kf_sample_t);
    case KF_MSG_SYNC_REQ: return sizeof(kf_sync_req_t);
    case KF_MSG_SYNC_RESP: return sizeof(kf_sync_resp_t);
    case KF_MSG_CONFIG: return sizeof(kf_config_t);
    case KF_MSG_ACK: return sizeof(kf_ack_t);
    case KF_MSG_NACK: return sizeof(kf_nack_t);
    case KF_MSG_STATUS: return sizeof(kf_status_t);
    case KF_MSG_ERROR: return sizeof(kf_error_t);
    default: return 0;
    }
}
