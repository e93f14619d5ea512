// softsense reference firmware: 12 LDR channels sampled on a 1 kHz timer, streamed as
// softsense binary frames (protocol v1, see softsense_frame.h and docs/runtime.md).
//
// Board: an ATmega32U4 board (Arduino Leonardo / Micro): native USB (the baud rate is
// irrelevant; 36 B x 1 kHz = 288 kbit/s is fine over USB CDC) and exactly 12 analog inputs
// A0..A11. On other boards set N_CHANNELS / PINS; a classic UART link needs >= 1 Mbaud.
// The sketch folder is firmware/ (Arduino compiles firmware.ino + softsense_frame.c; the
// host/ folder is ignored by the Arduino build).
//
// Timing: Timer1 in CTC mode raises an interrupt every 1000 us; the ISR only latches the
// timestamp and a flag. loop() samples all channels and writes the frame. With the ADC clock
// at 1 MHz (prescaler 16) a conversion takes ~13 us, 12 channels ~170 us. If loop() ever
// misses a tick, `missed` grows and the host sees a sequence gap (seq still counts ticks).
// Set CSV_MODE to 1 for the CSV line mode ("seq,t_us,v1,...,v12").

#include <Arduino.h>
#include "softsense_frame.h"

#define N_CHANNELS 12
#define CSV_MODE 0
static const uint8_t PINS[N_CHANNELS] = {A0, A1, A2, A3, A4, A5, A6, A7, A8, A9, A10, A11};

static volatile uint8_t tick = 0;
static volatile uint16_t tick_seq = 0;
static volatile uint32_t tick_us = 0;
static volatile uint16_t missed = 0;
static uint8_t frame[SS_FRAME_SIZE(N_CHANNELS)];
static uint16_t values[N_CHANNELS];

#if defined(__AVR__)
ISR(TIMER1_COMPA_vect) {
  if (tick) missed++;
  tick_seq++;
  tick_us = micros();
  tick = 1;
}

static void start_timer_1khz(void) {
  noInterrupts();
  TCCR1A = 0;
  TCCR1B = 0;
  TCNT1 = 0;
  OCR1A = (F_CPU / 8 / 1000) - 1;       // 16 MHz / 8 / 1000 Hz - 1 = 1999
  TCCR1B |= (1 << WGM12) | (1 << CS11); // CTC, prescaler 8
  TIMSK1 |= (1 << OCIE1A);
  interrupts();
}

static void fast_adc(void) {
  // ADC prescaler 16 (1 MHz ADC clock at 16 MHz): 10-bit results stay usable for slowly
  // varying LDR voltages, conversions take ~13 us instead of ~104 us.
  ADCSRA = (ADCSRA & ~0x07) | 0x04;
}
#else
// Portable fallback: pace on micros() (no timer ISR).
static uint32_t next_us = 0;
static void start_timer_1khz(void) { next_us = micros() + 1000; }
static void fast_adc(void) {}
static void poll_tick(void) {
  uint32_t now = micros();
  if ((int32_t)(now - next_us) >= 0) {
    if (tick) missed++;
    next_us += 1000;
    tick_seq++;
    tick_us = now;
    tick = 1;
  }
}
#endif

void setup() {
  Serial.begin(2000000);  // ignored by native USB CDC; used by UART boards
  while (!Serial) { }
  fast_adc();
  start_timer_1khz();
}

void loop() {
#if !defined(__AVR__)
  poll_tick();
#endif
  if (!tick) return;
  noInterrupts();
  uint16_t seq = tick_seq;
  uint32_t t_us = tick_us;
  tick = 0;
  interrupts();
  for (uint8_t i = 0; i < N_CHANNELS; ++i) values[i] = (uint16_t)analogRead(PINS[i]);
#if CSV_MODE
  Serial.print(seq);
  Serial.print(',');
  Serial.print(t_us);
  for (uint8_t i = 0; i < N_CHANNELS; ++i) { Serial.print(','); Serial.print(values[i]); }
  Serial.print('\n');
#else
  size_t n = ss_encode_frame(frame, sizeof frame, seq, t_us, values, N_CHANNELS);
  // Serial.write blocks when the USB buffer is full (host not reading): the next ticks are
  // then counted as missed and show up as a sequence gap on the host.
  Serial.write(frame, n);
#endif
}
