/* softsense_frame.c - see softsense_frame.h. */
#include "softsense_frame.h"

#include <string.h>

uint16_t ss_crc16_update(uint16_t crc, const uint8_t *data, size_t n)
{
    size_t i;
    int b;
    for (i = 0; i < n; ++i) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (b = 0; b < 8; ++b) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

uint16_t ss_crc16(const uint8_t *data, size_t n) { return ss_crc16_update(0xFFFFu, data, n); }

static void put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)(v & 0xFFu); p[1] = (uint8_t)(v >> 8); }

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

size_t ss_encode_frame(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us,
                       const uint16_t *values, uint8_t n_channels)
{
    size_t size, i;
    uint16_t crc;
    if (n_channels < 1u || n_channels > SS_MAX_CHANNELS) return 0;
    size = SS_FRAME_SIZE(n_channels);
    if (cap < size) return 0;
    out[0] = SS_SYNC0;
    out[1] = SS_SYNC1;
    out[2] = SS_PROTOCOL_VERSION;
    out[3] = n_channels;
    put_u16(out + 4, seq);
    put_u16(out + 6, (uint16_t)(t_us & 0xFFFFu));
    put_u16(out + 8, (uint16_t)(t_us >> 16));
    for (i = 0; i < n_channels; ++i) put_u16(out + SS_HEADER_SIZE + 2u * i, values[i]);
    crc = ss_crc16(out + 2, size - 4u);
    put_u16(out + size - 2u, crc);
    return size;
}

void ss_decoder_init(ss_decoder_t *d, uint8_t fixed_channels)
{
    memset(d, 0, sizeof(*d));
    d->fixed_channels = fixed_channels;
}

/* Is buf[0..len) a viable prefix of a frame? 1 yes, 0 no. */
static int viable(const ss_decoder_t *d, const uint8_t *b, size_t len)
{
    if (len >= 1 && b[0] != SS_SYNC0) return 0;
    if (len >= 2 && b[1] != SS_SYNC1) return 0;
    if (len >= 3 && b[2] != SS_PROTOCOL_VERSION) return 0;
    if (len >= 4) {
        if (d->fixed_channels ? b[3] != d->fixed_channels : (b[3] < 1u || b[3] > SS_MAX_CHANNELS)) return 0;
    }
    return 1;
}

/* Drop the first byte of the candidate and rescan the rest for a viable prefix. */
static void shift_one(ss_decoder_t *d)
{
    size_t k = 1;
    d->bytes_skipped += 1;
    while (k < d->len && !viable(d, d->buf + k, d->len - k)) {
        ++k;
        d->bytes_skipped += 1;
    }
    memmove(d->buf, d->buf + k, d->len - k);
    d->len -= k;
}

size_t ss_decoder_feed(ss_decoder_t *d, const uint8_t *data, size_t n, ss_frame_t *out, size_t max_out)
{
    size_t i, j, written = 0;
    for (i = 0; i < n; ++i) {
        d->buf[d->len++] = data[i];
        for (;;) {
            size_t size;
            if (d->len == 0) break;
            if (!viable(d, d->buf, d->len)) { shift_one(d); continue; }
            if (d->len < 4) break;
            size = SS_FRAME_SIZE(d->buf[3]);
            if (d->len < size) break;
            if (ss_crc16(d->buf + 2, size - 4u) != get_u16(d->buf + size - 2u)) {
                d->crc_errors += 1;
                shift_one(d);
                continue;
            }
            d->good += 1;
            if (written < max_out) {
                ss_frame_t *f = &out[written++];
                f->seq = get_u16(d->buf + 4);
                f->t_us = (uint32_t)get_u16(d->buf + 6) | ((uint32_t)get_u16(d->buf + 8) << 16);
                f->n_channels = d->buf[3];
                for (j = 0; j < f->n_channels; ++j) f->values[j] = get_u16(d->buf + SS_HEADER_SIZE + 2u * j);
            }
            memmove(d->buf, d->buf + size, d->len - size);
            d->len -= size;
        }
    }
    return written;
}
