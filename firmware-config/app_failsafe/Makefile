# Out-of-tree app build (crazyflie-firmware docs/userguides/app_layer.md). Point
# CRAZYFLIE_BASE at a checkout of crazyflie-firmware (release 2026.08), then `make` and
# `make cload` (or `cfloader flash build/cf2.bin stm32-fw`).
CRAZYFLIE_BASE ?= ../../../crazyflie-firmware
OOT_CONFIG := $(PWD)/app-config
EXTRA_CFLAGS += -I$(PWD)/src
include $(CRAZYFLIE_BASE)/tools/make/oot.mk
