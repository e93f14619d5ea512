/* softsense_frame.h - framing of the softsense LDR sensor stream (protocol version 1).
 *
 * Plain C99, no dynamic memory, no Arduino dependency: the same file is compiled into the
 * Arduino sketch (firmware.ino) and, on the host, into the test driver (host/ss_test_driver.c)
 * that checks it frame-for-frame against the Python encoder/decoder (softsense.runtime.protocol).
 *
 * Frame (little-endian):
 *   0   2    sync        0xA5 0x5A
 *   2   1    version     1
 *   3   1    n_channels  C (1..SS_MAX_CHANNELS)
 *   4   2    seq         uint16, +1 per sample, wraps
 *   6   4    t_us        uint32 microcontroller time, microseconds, wraps
 *   10  2C   values      C x uint16 ADC counts
 *   10+2C 2  crc         CRC-16/CCITT-FALSE over bytes 2 .. 10+2C-1
 * CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0, check("123456789") = 0x29B1.
 */
#ifndef SOFTSENSE_FRAME_H
#define SOFTSENSE_FRAME_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define SS_SYNC0 0xA5u
#define SS_SYNC1 0x5Au
#define SS_PROTOCOL_VERSION 1u
#define SS_MAX_CHANNELS 32u
#define SS_HEADER_SIZE 10u
#define SS_FRAME_SIZE(c) (SS_HEADER_SIZE + 2u * (c) + 2u)
#define SS_MAX_FRAME_SIZE SS_FRAME_SIZE(SS_MAX_CHANNELS)

/* CRC-16/CCITT-FALSE of n bytes, continuing from crc (start with 0xFFFF). */
uint16_t ss_crc16_update(uint16_t crc, const uint8_t *data, size_t n);
uint16_t ss_crc16(const uint8_t *data, size_t n);

/* Encode one frame into out (capacity cap bytes). Returns the frame size, or 0 if
 * n_channels is out of range or cap is too small. */
size_t ss_encode_frame(uint8_t *out, size_t cap, uint16_t seq, uint32_t t_us,
                       const uint16_t *values, uint8_t n_channels);

/* Streaming decoder: push bytes one at a time; same acceptance rules as the Python
 * FrameDecoder (resync by rescanning from the byte after a rejected sync). */
typedef struct {
    uint16_t seq;
    uint32_t t_us;
    uint8_t n_channels;
    uint16_t values[SS_MAX_CHANNELS];
} ss_frame_t;

typedef struct {
    uint8_t buf[SS_MAX_FRAME_SIZE];
    size_t len;              /* bytes held in buf (a candidate frame starting with sync) */
    uint8_t fixed_channels;  /* 0: accept 1..SS_MAX_CHANNELS */
    uint32_t good, crc_errors, bytes_skipped;
} ss_decoder_t;

void ss_decoder_init(ss_decoder_t *d, uint8_t fixed_channels);

/* Feed n bytes; decoded frames are written to out (capacity max_out). Returns the number of
 * frames written (frames beyond max_out are counted in good but dropped). */
size_t ss_decoder_feed(ss_decoder_t *d, const uint8_t *data, size_t n, ss_frame_t *out, size_t max_out);

#ifdef __cplusplus
}
#endif

#endif /* SOFTSENSE_FRAME_H */
