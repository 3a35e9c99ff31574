/* Test harness for the C reference codec (host-side only: uses stdio/stdlib, unlike the codec).
 *
 *   test_harness decode FRAME.bin   print the decoded message in the line format below
 *   test_harness encode MSG.txt     read the line format, print the encoded frame as hex
 *   test_harness stream BYTES.bin   decode a byte stream: one "frame TYPE NODE SEQ" line per
 *                                   frame, then "errors <kind> <count> ..." and "frames N"
 *   test_harness selftest           CRC check value and COBS corner cases; prints "ok"
 *
 * Line format (firmware_proto/golden.py:to_harness_text): "type NAME", "node N", "seq N",
 * "field NAME VALUE", "item I NAME VALUE"; decode also prints "version N" first.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "kf_messages_desc.h"
#include "kf_proto.h"

static union { uint64_t u; double d; unsigned char b[16384]; } store;
static const char *ERR_NAMES[KF_N_ERRORS] = {"cobs", "short", "too_long", "crc", "version",
                                             "unknown_type", "payload", "buffer"};

static const kf_msg_desc_t *find_type(uint8_t type)
{
    size_t i;
    for (i = 0; i < KF_N_MSG_DESCS; i++)
        if (kf_msg_descs[i].type == type) return &kf_msg_descs[i];
    return NULL;
}

static const kf_msg_desc_t *find_name(const char *name)
{
    size_t i;
    for (i = 0; i < KF_N_MSG_DESCS; i++)
        if (strcmp(kf_msg_descs[i].name, name) == 0) return &kf_msg_descs[i];
    return NULL;
}

static unsigned char *read_file(const char *path, size_t *n)
{
    FILE *f = fopen(path, "rb");
    unsigned char *buf;
    long len;
    if (!f) { perror(path); exit(2); }
    fseek(f, 0, SEEK_END);
    len = ftell(f);
    fseek(f, 0, SEEK_SET);
    buf = malloc((size_t)len + 1);
    if (!buf || fread(buf, 1, (size_t)len, f) != (size_t)len) { perror(path); exit(2); }
    fclose(f);
    *n = (size_t)len;
    return buf;
}

static void print_value(const char *prefix, const kf_field_desc_t *fd, const unsigned char *base)
{
    const unsigned char *p = base + fd->offset;
    switch (fd->kind) {
    case KF_U8: printf("%s %s %u\n", prefix, fd->name, (unsigned)*(const uint8_t *)p); break;
    case KF_U16: printf("%s %s %u\n", prefix, fd->name, (unsigned)*(const uint16_t *)p); break;
    case KF_U32: printf("%s %s %lu\n", prefix, fd->name, (unsigned long)*(const uint32_t *)p); break;
    case KF_U64:
        printf("%s %s %llu\n", prefix, fd->name, (unsigned long long)*(const uint64_t *)p);
        break;
    case KF_I16: printf("%s %s %d\n", prefix, fd->name, (int)*(const int16_t *)p); break;
    case KF_F32: printf("%s %s %.9g\n", prefix, fd->name, (double)*(const float *)p); break;
    case KF_STR: {
        size_t k;
        printf("%s %s ", prefix, fd->name);
        for (k = 0; k < fd->size && p[k]; k++) putchar(p[k]);
        putchar('\n');
        break;
    }
    default: break;
    }
}

static void set_value(const kf_field_desc_t *fd, unsigned char *base, const char *text)
{
    unsigned char *p = base + fd->offset;
    switch (fd->kind) {
    case KF_U8: *(uint8_t *)p = (uint8_t)strtoul(text, NULL, 10); break;
    case KF_U16: *(uint16_t *)p = (uint16_t)strtoul(text, NULL, 10); break;
    case KF_U32: *(uint32_t *)p = (uint32_t)strtoul(text, NULL, 10); break;
    case KF_U64: *(uint64_t *)p = (uint64_t)strtoull(text, NULL, 10); break;
    case KF_I16: *(int16_t *)p = (int16_t)strtol(text, NULL, 10); break;
    case KF_F32: *(float *)p = (float)strtod(text, NULL); break;
    case KF_STR: {
        size_t len = strlen(text);
        memset(p, 0, fd->size);
        memcpy(p, text, len < fd->size ? len : fd->size);
        break;
    }
    default: break;
    }
}

static int print_message(const kf_frame_t *fr)
{
    const kf_msg_desc_t *md = find_type(fr->type);
    size_t i, r, n;
    char prefix[32];
    int rc;
    if (!md || kf_msg_struct_size(fr->type) > sizeof store.b) return 1;
    memset(store.b, 0, sizeof store.b);
    rc = kf_unpack(fr->type, fr->payload, fr->payload_len, store.b);
    if (rc != 0) { printf("error payload\n"); return 1; }
    printf("version %u\ntype %s\nnode %u\nseq %u\n", (unsigned)fr->version, md->name,
           (unsigned)fr->node, (unsigned)fr->seq);
    for (i = 0; i < md->n_fields; i++) print_value("field", &md->fields[i], store.b);
    if (md->rec_fields) {
        n = store.b[md->count_offset];
        for (r = 0; r < n; r++) {
            sprintf(prefix, "item %lu", (unsigned long)r);
            for (i = 0; i < md->n_rec_fields; i++)
                print_value(prefix, &md->rec_fields[i],
                            store.b + md->recs_offset + r * md->rec_size);
        }
    }
    return 0;
}

static int cmd_decode(const char *path)
{
    size_t n, i, frames = 0;
    unsigned char *buf = read_file(path, &n);
    kf_decoder_t d;
    kf_frame_t fr;
    int rc, status = 0;
    kf_decoder_init(&d, KF_PROTOCOL_VERSION);
    for (i = 0; i < n; i++) {
        rc = kf_decoder_push(&d, buf[i], &fr);
        if (rc == KF_FRAME) { frames++; status |= print_message(&fr); }
        else if (rc < 0) { printf("error %s\n", ERR_NAMES[-rc - 1]); status = 1; }
    }
    free(buf);
    return (frames == 1 && status == 0) ? 0 : 1;
}

static int cmd_encode(const char *path)
{
    FILE *f = fopen(path, "r");
    char line[512], word[64], name[64];
    const kf_msg_desc_t *md = NULL;
    unsigned node = 0, seq = 0;
    unsigned long item;
    size_t i, count = 0;
    uint8_t out[KF_MAX_WIRE];
    size_t out_n = 0;
    if (!f) { perror(path); return 2; }
    memset(store.b, 0, sizeof store.b);
    while (fgets(line, sizeof line, f)) {
        char *nl = strchr(line, '\n');
        int used = 0;
        if (nl) *nl = 0;
        if (sscanf(line, "%63s", word) != 1) continue;
        if (strcmp(word, "type") == 0) {
            md = find_name(line + 5);
            if (!md) { fprintf(stderr, "unknown type %s\n", line + 5); return 2; }
        } else if (strcmp(word, "node") == 0) {
            node = (unsigned)strtoul(line + 5, NULL, 10);
        } else if (strcmp(word, "seq") == 0) {
            seq = (unsigned)strtoul(line + 4, NULL, 10);
        } else if (strcmp(word, "field") == 0 && md) {
            if (sscanf(line, "field %63s %n", name, &used) < 1) return 2;
            for (i = 0; i < md->n_fields; i++)
                if (strcmp(md->fields[i].name, name) == 0)
                    set_value(&md->fields[i], store.b, line + used);
        } else if (strcmp(word, "item") == 0 && md && md->rec_fields) {
            if (sscanf(line, "item %lu %63s %n", &item, name, &used) < 2) return 2;
            if (item >= md->max_count) return 2;
            if (item + 1 > count) count = item + 1;
            for (i = 0; i < md->n_rec_fields; i++)
                if (strcmp(md->rec_fields[i].name, name) == 0)
                    set_value(&md->rec_fields[i], store.b + md->recs_offset + item * md->rec_size,
                              line + used);
        }
    }
    fclose(f);
    if (!md) return 2;
    if (md->rec_fields) store.b[md->count_offset] = (unsigned char)count;
    if (kf_msg_encode(md->type, (uint8_t)node, (uint16_t)seq, store.b, out, sizeof out, &out_n)
        != KF_NONE)
        return 1;
    for (i = 0; i < out_n; i++) printf("%02x", out[i]);
    printf("\n");
    return 0;
}

static int cmd_stream(const char *path)
{
    size_t n, i;
    unsigned char *buf = read_file(path, &n);
    kf_decoder_t d;
    kf_frame_t fr;
    const kf_msg_desc_t *md;
    int k;
    kf_decoder_init(&d, KF_PROTOCOL_VERSION);
    for (i = 0; i < n; i++) {
        if (kf_decoder_push(&d, buf[i], &fr) != KF_FRAME) continue;
        md = find_type(fr.type);
        if (kf_unpack(fr.type, fr.payload, fr.payload_len, store.b) != 0) {
            d.frames--;
            d.errors[-KF_ERR_PAYLOAD - 1]++; /* count as the Python decoder does */
            continue;
        }
        printf("frame %s %u %u\n", md ? md->name : "?", (unsigned)fr.node, (unsigned)fr.seq);
    }
    printf("errors");
    for (k = 0; k < KF_N_ERRORS - 1; k++) printf(" %s %lu", ERR_NAMES[k], (unsigned long)d.errors[k]);
    printf("\nframes %lu\n", (unsigned long)d.frames);
    free(buf);
    return 0;
}

static int cmd_selftest(void)
{
    static const uint8_t check[] = "123456789";
    uint8_t in[600], enc[700], dec[700];
    size_t i, n, m;
    if (kf_crc16(check, 9, 0xFFFFu) != 0x29B1u) { printf("crc check failed\n"); return 1; }
    /* empty input encodes to 01 */
    if (kf_cobs_encode(in, 0, enc) != 1 || enc[0] != 1) { printf("cobs empty failed\n"); return 1; }
    /* 254 non-zero bytes: FF + 254 bytes, no trailing 01 */
    for (i = 0; i < 600; i++) in[i] = (uint8_t)(1 + i % 255);
    n = kf_cobs_encode(in, 254, enc);
    if (n != 255 || enc[0] != 0xFF) { printf("cobs 254 failed\n"); return 1; }
    for (m = 0; m < 600; m += 37) {
        in[m] = 0;
        n = kf_cobs_encode(in, 600, enc);
        for (i = 0; i < n; i++) if (enc[i] == 0) { printf("zero in cobs output\n"); return 1; }
        if (kf_cobs_decode(enc, n, dec, sizeof dec, &i) != KF_NONE || i != 600 ||
            memcmp(in, dec, 600) != 0) { printf("cobs round trip failed\n"); return 1; }
    }
    printf("ok\n");
    return 0;
}

int main(int argc, char **argv)
{
    if (argc == 2 && strcmp(argv[1], "selftest") == 0) return cmd_selftest();
    if (argc != 3) {
        fprintf(stderr, "usage: test_harness decode|encode|stream FILE | selftest\n");
        return 2;
    }
    if (strcmp(argv[1], "decode") == 0) return cmd_decode(argv[2]);
    if (strcmp(argv[1], "encode") == 0) return cmd_encode(argv[2]);
    if (strcmp(argv[1], "stream") == 0) return cmd_stream(argv[2]);
    fprintf(stderr, "unknown command %s\n", argv[1]);
    return 2;
}
