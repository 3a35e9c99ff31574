/* kinefuse wire protocol: C99 reference codec for node firmware.
 *
 * Frame on the wire:  0x00 COBS(header | payload | crc16) 0x00
 *   header = version u16, type u8, node u8, seq u16 (little-endian)
 *   crc16  = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over header | payload, little-endian
 * See ../PROTOCOL.md. Message structs and pack/unpack are generated into kf_messages.h/.c.
 *
 * No malloc, no libc beyond string.h (memcpy, size_t) and stdint.h. Buffers are the caller's.
 */
#ifndef KF_PROTO_H
#define KF_PROTO_H

#include <stdint.h>
#include <string.h>

#include "kf_messages.h"

/* Results (>= 0 success). Negative values are errors, one per decoder error kind. */
#define KF_NONE 0
#define KF_FRAME 1
#define KF_ERR_COBS (-1)
#define KF_ERR_SHORT (-2)
#define KF_ERR_TOO_LONG (-3)
#define KF_ERR_CRC (-4)
#define KF_ERR_VERSION (-5)
#define KF_ERR_UNKNOWN_TYPE (-6)
#define KF_ERR_PAYLOAD (-7)
#define KF_ERR_BUFFER (-8) /* the caller's output buffer is too small */
#define KF_N_ERRORS 8

/* Bytes needed to encode n bytes with COBS (no delimiters). */
#define KF_COBS_MAX(n) ((n) + (n) / 254u + 1u)
/* Bytes of the largest frame on the wire, both delimiters included. */
#define KF_MAX_WIRE (KF_MAX_ENCODED + 2u)

static inline void kf_put_u8(uint8_t *p, uint8_t v) { p[0] = v; }
static inline void kf_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void kf_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
static inline void kf_put_u64(uint8_t *p, uint64_t v)
{
    kf_put_u32(p, (uint32_t)v); kf_put_u32(p + 4, (uint32_t)(v >> 32));
}
static inline void kf_put_f32(uint8_t *p, float f)
{
    uint32_t v; memcpy(&v, &f, 4); kf_put_u32(p, v); /* IEEE-754 binary32 assumed */
}
static inline uint8_t kf_get_u8(const uint8_t *p) { return p[0]; }
static inline uint16_t kf_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t kf_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline uint64_t kf_get_u64(const uint8_t *p)
{
    return (uint64_t)kf_get_u32(p) | ((uint64_t)kf_get_u32(p + 4) << 32);
}
static inline float kf_get_f32(const uint8_t *p)
{
    uint32_t v = kf_get_u32(p); float f; memcpy(&f, &v, 4); return f;
}

/* CRC-16/CCITT-FALSE of n bytes, continuing from crc (start with 0xFFFF). */
uint16_t kf_crc16(const uint8_t *data, size_t n, uint16_t crc);

/* COBS-encode n bytes into out (room for KF_COBS_MAX(n)); returns the encoded length. */
size_t kf_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* Decode n COBS bytes (no delimiter) into out (cap bytes); *out_n = decoded length.
 * Returns KF_NONE, KF_ERR_COBS or KF_ERR_BUFFER. */
int kf_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_n);

/* One decoded frame; payload points into the decoder's (or caller's) work buffer. */
typedef struct {
    uint16_t version;
    uint8_t type;
    uint8_t node;
    uint16_t seq;
    const uint8_t *payload;
    size_t payload_len;
} kf_frame_t;

/* Build a complete wire frame (both delimiters) from a payload. Uses KF_MAX_FRAME bytes of stack.
 * Returns KF_NONE and *out_n, or KF_ERR_BUFFER / KF_ERR_PAYLOAD (payload too long). */
int kf_frame_encode(uint16_t version, uint8_t type, uint8_t node, uint16_t seq,
                    const uint8_t *payload, size_t plen, uint8_t *out, size_t cap, size_t *out_n);
/* Pack msg (the kf_<name>_t of type) and build its frame with KF_PROTOCOL_VERSION. */
int kf_msg_encode(uint8_t type, uint8_t node, uint16_t seq, const void *msg,
                  uint8_t *out, size_t cap, size_t *out_n);
/* Decode the COBS bytes of one frame (no delimiters) using work (cap bytes): checks length,
 * CRC, version (against `version`) and that the type is known. Returns KF_FRAME or an error. */
int kf_frame_decode(const uint8_t *enc, size_t n, uint8_t *work, size_t cap, uint16_t version,
                    kf_frame_t *out);

/* Byte-at-a-time stream decoder (e.g. from a UART interrupt), resynchronising on 0x00. */
typedef struct {
    uint8_t enc[KF_MAX_ENCODED];
    uint8_t raw[KF_MAX_ENCODED];
    size_t len;
    uint8_t discarding;
    uint16_t version;
    uint32_t frames;
    uint32_t errors[KF_N_ERRORS]; /* errors[-code - 1] counts error code `code` */
} kf_decoder_t;

void kf_decoder_init(kf_decoder_t *d, uint16_t version);
/* Push one byte. Returns KF_NONE, KF_FRAME (then *out is valid until the next push) or an error
 * code (already counted; decoding goes on with the next frame). */
int kf_decoder_push(kf_decoder_t *d, uint8_t byte, kf_frame_t *out);

#endif
