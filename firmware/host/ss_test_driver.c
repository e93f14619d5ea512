/* Host test driver for softsense_frame.c (built by firmware/Makefile, run by tests/runtime).
 *
 * Reads test vectors (firmware/test_vectors.txt format) on stdin and prints, line by line:
 *   CHECK <crc of "123456789" in hex>
 *   F <hex frame>                          for each "F seq t_us n v1..vn hex" vector (C encoding)
 *   D <seq> <t_us> <n> <v1> .. <vn>        for each frame the C decoder finds in an "S" stream
 *   E <good> <crc_errors> <bytes_skipped>  after each "S fixed_channels hex" stream
 */
#define _POSIX_C_SOURCE 200809L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../softsense_frame.h"

static int hexval(int c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static size_t unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && n < cap) {
        int hi = hexval(s[0]), lo = hexval(s[1]);
        if (hi < 0 || lo < 0) break;
        out[n++] = (uint8_t)(hi * 16 + lo);
        s += 2;
    }
    return n;
}

int main(void)
{
    char *line = NULL;
    size_t cap = 0;
    ssize_t got;
    const char *check = "123456789";
    printf("CHECK %04x\n", ss_crc16((const uint8_t *)check, strlen(check)));
    while ((got = getline(&line, &cap, stdin)) > 0) {
        if (line[0] == 'F' && line[1] == ' ') {
            char *p = line + 2, *end;
            unsigned long seq = strtoul(p, &end, 10);
            unsigned long t = strtoul(end, &end, 10);
            unsigned long n = strtoul(end, &end, 10);
            uint16_t v[SS_MAX_CHANNELS];
            uint8_t frame[SS_MAX_FRAME_SIZE];
            size_t i, size;
            if (n > SS_MAX_CHANNELS) n = SS_MAX_CHANNELS;
            for (i = 0; i < n; ++i) v[i] = (uint16_t)strtoul(end, &end, 10);
            size = ss_encode_frame(frame, sizeof frame, (uint16_t)seq, (uint32_t)t, v, (uint8_t)n);
            printf("F ");
            for (i = 0; i < size; ++i) printf("%02x", frame[i]);
            printf("\n");
        } else if (line[0] == 'S' && line[1] == ' ') {
            char *end;
            unsigned long fixed = strtoul(line + 2, &end, 10);
            size_t hexlen, n, k, j, i;
            uint8_t *bytes;
            ss_decoder_t dec;
            ss_frame_t frames[8];
            while (*end == ' ') ++end;
            hexlen = strlen(end);
            bytes = (uint8_t *)malloc(hexlen / 2 + 1);
            if (!bytes) return 1;
            n = unhex(end, bytes, hexlen / 2 + 1);
            ss_decoder_init(&dec, (uint8_t)fixed);
            /* feed in uneven chunks to exercise the streaming state */
            for (i = 0; i < n;) {
                size_t chunk = 1 + (i * 7) % 23, got_frames;
                if (chunk > n - i) chunk = n - i;
                got_frames = ss_decoder_feed(&dec, bytes + i, chunk, frames, 8);
                for (k = 0; k < got_frames; ++k) {
                    printf("D %u %lu %u", frames[k].seq, (unsigned long)frames[k].t_us, frames[k].n_channels);
                    for (j = 0; j < frames[k].n_channels; ++j) printf(" %u", frames[k].values[j]);
                    printf("\n");
                }
                i += chunk;
            }
            printf("E %lu %lu %lu\n", (unsigned long)dec.good, (unsigned long)dec.crc_errors,
                   (unsigned long)dec.bytes_skipped);
            free(bytes);
        }
    }
    free(line);
    return 0;
}
