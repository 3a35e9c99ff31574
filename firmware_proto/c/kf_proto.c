/* kinefuse wire protocol: framing (COBS, CRC-16/CCITT-FALSE, header) and the stream decoder. */
#include "kf_proto.h"

uint16_t kf_crc16(const uint8_t *data, size_t n, uint16_t crc)
{
    size_t i;
    int b;
    for (i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (b = 0; b < 8; b++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t kf_cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t i, code_at = 0, o = 1;
    uint8_t code = 1;
    for (i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            code++;
            /* A full 254-byte block: close it; open the next only if data follows, so a trailing
             * full block ends without an extra 0x01 (as the reference COBS does). */
            if (code == 0xFF && i + 1 < n) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int kf_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_n)
{
    size_t i = 0, o = 0, j, k;
    while (i < n) {
        uint8_t code = in[i];
        if (code == 0) return KF_ERR_COBS;
        j = i + code;
        if (j > n) return KF_ERR_COBS;
        for (k = i + 1; k < j; k++) {
            if (in[k] == 0) return KF_ERR_COBS;
            if (o >= cap) return KF_ERR_BUFFER;
            out[o++] = in[k];
        }
        if (code != 0xFF && j < n) {
            if (o >= cap) return KF_ERR_BUFFER;
            out[o++] = 0;
        }
        i = j;
    }
    *out_n = o;
    return KF_NONE;
}

int kf_frame_encode(uint16_t version, uint8_t type, uint8_t node, uint16_t seq,
                    const uint8_t *payload, size_t plen, uint8_t *out, size_t cap, size_t *out_n)
{
    uint8_t body[KF_MAX_FRAME];
    size_t n;
    uint16_t crc;
    if (plen > KF_MAX_PAYLOAD) return KF_ERR_PAYLOAD;
    n = KF_HEADER_SIZE + plen + 2u;
    if (cap < KF_COBS_MAX(n) + 2u) return KF_ERR_BUFFER;
    kf_put_u16(body, version);
    body[2] = type;
    body[3] = node;
    kf_put_u16(body + 4, seq);
    if (plen) memcpy(body + KF_HEADER_SIZE, payload, plen);
    crc = kf_crc16(body, KF_HEADER_SIZE + plen, 0xFFFFu);
    kf_put_u16(body + KF_HEADER_SIZE + plen, crc);
    out[0] = 0;
    n = kf_cobs_encode(body, n, out + 1);
    out[n + 1] = 0;
    *out_n = n + 2u;
    return KF_NONE;
}

int kf_msg_encode(uint8_t type, uint8_t node, uint16_t seq, const void *msg,
                  uint8_t *out, size_t cap, size_t *out_n)
{
    uint8_t payload[KF_MAX_PAYLOAD];
    size_t plen;
    if (kf_msg_struct_size(type) == 0) return KF_ERR_UNKNOWN_TYPE;
    plen = kf_pack(type, msg, payload);
    if (plen == 0) return KF_ERR_PAYLOAD;
    return kf_frame_encode(KF_PROTOCOL_VERSION, type, node, seq, payload, plen, out, cap, out_n);
}

int kf_frame_decode(const uint8_t *enc, size_t n, uint8_t *work, size_t cap, uint16_t version,
                    kf_frame_t *out)
{
    size_t raw_n = 0;
    int rc;
    if (n > KF_MAX_ENCODED) return KF_ERR_TOO_LONG;
    rc = kf_cobs_decode(enc, n, work, cap, &raw_n);
    if (rc == KF_ERR_BUFFER) return KF_ERR_TOO_LONG;
    if (rc != KF_NONE) return rc;
    if (raw_n < KF_HEADER_SIZE + 2u) return KF_ERR_SHORT;
    if (kf_crc16(work, raw_n - 2u, 0xFFFFu) != kf_get_u16(work + raw_n - 2u)) return KF_ERR_CRC;
    out->version = kf_get_u16(work);
    out->type = work[2];
    out->node = work[3];
    out->seq = kf_get_u16(work + 4);
    out->payload = work + KF_HEADER_SIZE;
    out->payload_len = raw_n - KF_HEADER_SIZE - 2u;
    if (out->version != version) return KF_ERR_VERSION;
    if (kf_msg_struct_size(out->type) == 0) return KF_ERR_UNKNOWN_TYPE;
    return KF_FRAME;
}

void kf_decoder_init(kf_decoder_t *d, uint16_t version)
{
    memset(d, 0, sizeof *d);
    d->version = version;
}

static int kf_count(kf_decoder_t *d, int rc)
{
    if (rc < 0 && -rc <= KF_N_ERRORS) d->errors[-rc - 1]++;
    else if (rc == KF_FRAME) d->frames++;
    return rc;
}

int kf_decoder_push(kf_decoder_t *d, uint8_t byte, kf_frame_t *out)
{
    size_t n;
    if (byte != 0) {
        if (d->discarding) return KF_NONE;
        if (d->len >= KF_MAX_ENCODED) {
            /* Length ceiling: drop everything up to the next delimiter, count it once. */
            d->discarding = 1;
            d->len = 0;
            return kf_count(d, KF_ERR_TOO_LONG);
        }
        d->enc[d->len++] = byte;
        return KF_NONE;
    }
    if (d->discarding) {
        d->discarding = 0;
        d->len = 0;
        return KF_NONE;
    }
    if (d->len == 0) return KF_NONE; /* empty frame: leading delimiter or idle filler */
    n = d->len;
    d->len = 0;
    return kf_count(d, kf_frame_decode(d->enc, n, d->raw, sizeof d->raw, d->version, out));
}
