# Two entry points: `make demo` and `make test`. Both run `make setup` first, which is
# idempotent and does every step a bare Debian (bookworm) machine needs, as root.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# Re-install the project only when its dependency list changes.
STAMP := $(VENV)/.cotd-installed-$(shell cat pyproject.toml | md5sum | cut -c1-12)

.PHONY: setup vulkan venv demo test bench clean-venv

setup: vulkan $(STAMP)

# SAPIEN renders through Vulkan. On a CPU machine that means Mesa's lavapipe, and SAPIEN
# refuses Mesa < 24.3 (plain bookworm ships 22.3), so take it from bookworm-backports.
vulkan:
	@set -e; \
	have=$$(dpkg-query -W -f='$${Version}' mesa-vulkan-drivers 2>/dev/null || true); \
	if [ -n "$$have" ] && dpkg --compare-versions "$$have" ge 24.3 && dpkg -s libvulkan1 >/dev/null 2>&1; then \
	  echo "vulkan: mesa-vulkan-drivers $$have already installed"; exit 0; fi; \
	if ! command -v apt-get >/dev/null; then \
	  echo "vulkan: not a Debian system; install a Vulkan driver (Mesa lavapipe >= 24.3 or a GPU driver) and libvulkan1 yourself"; exit 0; fi; \
	if [ "$$(id -u)" != 0 ]; then SUDO=sudo; else SUDO=; fi; \
	. /etc/os-release; \
	if [ "$$VERSION_CODENAME" = bookworm ]; then \
	  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then \
	    echo "deb http://deb.debian.org/debian bookworm-backports main" | $$SUDO tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null; fi; \
	  $$SUDO apt-get update -qq; \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1; \
	else \
	  $$SUDO apt-get update -qq; \
	  DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1; \
	fi; \
	echo "vulkan: installed mesa-vulkan-drivers $$(dpkg-query -W -f='$${Version}' mesa-vulkan-drivers)"

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(VENV)/bin/python
	@# Keep a torch that is already there (a GPU user's CUDA build); otherwise the CPU wheel.
	@$(PY) -c "import torch" 2>/dev/null && echo "torch: keeping $$($(PY) -c 'import torch; print(torch.__version__)')" \
	  || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev]"
	@rm -f $(VENV)/.cotd-installed-*
	@touch $(STAMP)

# The world, then the whole pipeline on its small default (demonstrations -> training -> subgoal
# quality -> horizon sweep); every step resumes, so a rerun only does what is missing.
demo: setup
	$(PY) -m cotd_maniskill.demo
	$(PY) -m eval.pipeline --out outputs/pipeline
	$(PY) -m cotd_maniskill.inspect outputs/pipeline/demos/train --out outputs/pipeline/demos_contact_sheet.png

test: setup
	$(PY) -m pytest -q -n auto --maxprocesses 4 --dist loadfile

bench: setup
	$(PY) -m cotd_maniskill.bench primitives

clean-venv:
	rm -rf $(VENV)
