# Developer entry points. The README's two commands are `make run` and `make test`.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Debian packages the tests need: the AVR toolchain and simavr for the firmware, chromium for the
# clinician-panel browser tests.
DEBIAN_PACKAGES := gcc-avr avr-libc binutils-avr simavr libsimavr-dev libsimavrparts1 libelf-dev \
                   make gcc chromium systemd git libusb-1.0-0
# Where `make install` puts the daemon on the cart; DESTDIR stages it (tests, packages).
PREFIX ?= /opt/needled
DESTDIR ?=

.PHONY: run test lint debian-deps venv firmware bytecode clean install

run: $(STAMP) bytecode
	$(BIN)/needled run

# The firmware is built first so a broken AVR, host or simavr build fails the run loudly
# instead of leaving its tests to skip.
test: debian-deps $(STAMP) firmware bytecode
	$(BIN)/pytest

# needled's modules compiled once, not in every process that imports them: where
# PYTHONDONTWRITEBYTECODE is set (it is on the machines this project is built on), no process
# caches them, and each simulator, daemon and tool the suite spawns (~130) compiled them
# again: 0.3-0.4 s a process.
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q needled

firmware:
	$(MAKE) -C firmware all host simavr

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy needled
	$(BIN)/lint-imports

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Installs only what is missing; needs root (or sudo) the first time.
debian-deps:
	@missing=$$(for p in $(DEBIAN_PACKAGES); do \
	    dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q 'ok installed' || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	    echo "installing Debian packages: $$missing"; \
	    SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	    $$SUDO apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	fi

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache firmware/build

# Once per cart, by a service engineer, as root: the code at $(PREFIX) with its own venv, the
# unit (hardened, see deploy/needled.service), udev rules, the needled user, its state folder,
# and /etc/needled/config.toml for the hardware (kept if there is one: it is the cart's).
# With DESTDIR set only the files are staged: no venv, no user, nothing activated.
install:
	install -d $(DESTDIR)$(PREFIX) $(DESTDIR)/etc/systemd/system $(DESTDIR)/etc/udev/rules.d \
	    $(DESTDIR)/usr/lib/sysusers.d $(DESTDIR)/usr/lib/tmpfiles.d $(DESTDIR)/etc/needled
	git archive --format=tar HEAD | tar -x -C $(DESTDIR)$(PREFIX)
	sed 's#@PREFIX@#$(PREFIX)#g' deploy/needled.service > $(DESTDIR)/etc/systemd/system/needled.service
	install -m 0644 deploy/needled-failed.service $(DESTDIR)/etc/systemd/system/
	install -m 0644 deploy/99-needled.rules $(DESTDIR)/etc/udev/rules.d/
	install -m 0644 deploy/needled.sysusers $(DESTDIR)/usr/lib/sysusers.d/needled.conf
	install -m 0644 deploy/needled.tmpfiles $(DESTDIR)/usr/lib/tmpfiles.d/needled.conf
	test -e $(DESTDIR)/etc/needled/config.toml || sed \
	    -e 's#^urdf_path = "urdf/#urdf_path = "$(PREFIX)/urdf/#' \
	    -e 's#^static_dir = "static"#static_dir = "$(PREFIX)/static"#' \
	    -e 's#^path = "var/journal.sqlite3"#path = "/var/lib/needled/journal.sqlite3"#' \
	    -e 's#^port = "/dev/ttyACM0"#port = "/dev/needled-mcu"#' \
	    -e '/^\[sim\]/,/^enabled = / s#^enabled = true#enabled = false#' \
	    config.toml > $(DESTDIR)/etc/needled/config.toml
	if [ -z "$(DESTDIR)" ]; then \
	    $(PYTHON) -m venv $(PREFIX)/.venv && \
	    $(PREFIX)/.venv/bin/pip install --quiet '$(PREFIX)[realsense]' && \
	    systemd-sysusers && systemd-tmpfiles --create needled.conf && \
	    udevadm control --reload && udevadm trigger --subsystem-match=tty --subsystem-match=usb && \
	    systemctl daemon-reload && \
	    $(PREFIX)/.venv/bin/needled check-config /etc/needled/config.toml && \
	    echo "installed: replace the development tokens in /etc/needled/config.toml," \
	         "then systemctl enable --now needled"; \
	fi
