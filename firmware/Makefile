# Host build of the firmware's framing code, for the tests (tests/runtime/test_firmware.py).
#   make -C firmware            build build/ss_test_driver
#   make -C firmware vectors    regenerate test_vectors.txt (needs the project's Python)
#   make -C firmware check      run the driver on the vectors
CC      ?= gcc
CFLAGS  ?= -std=c99 -O2 -Wall -Wextra -Werror -pedantic
BUILD   ?= build
PYTHON  ?= ../.venv/bin/python

all: $(BUILD)/ss_test_driver

$(BUILD)/ss_test_driver: host/ss_test_driver.c softsense_frame.c softsense_frame.h
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -o $@ host/ss_test_driver.c softsense_frame.c

vectors:
	$(PYTHON) make_test_vectors.py > test_vectors.txt

check: $(BUILD)/ss_test_driver
	$(BUILD)/ss_test_driver < test_vectors.txt

clean:
	rm -rf $(BUILD)

.PHONY: all vectors check clean
