# flexform: `make run` and `make test` set up .venv themselves (again when
# pyproject.toml changes), then run. Quiet when already set up.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
PYTEST_ARGS ?=
# Two pytest workers: the stack tests (tests/integration, one xdist group: never two stacks at
# once, tests/conftest.py) on one, the unit tests spread over both.
PYTEST_JOBS ?= -n 2 --dist loadgroup

.PHONY: run test bench lint clean-runs system-deps

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@echo "flexform: installing into $(VENV) (once, or when pyproject.toml changes)"
	@$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

RUN_CMD ?= up paper-s1

run: $(STAMP)
	@$(BIN)/flexform $(RUN_CMD)

# The two-host tests (ip netns, veth, nftables at the link) need root. As root on a Debian-like
# machine the set-up installs nftables when it is missing; elsewhere those tests skip, saying why.
system-deps:
	@if [ "$$(id -u)" = 0 ] && ! command -v nft >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then \
	  echo "flexform: installing nftables (the two-host tests' link faults)"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nftables >/dev/null 2>&1 \
	    || echo "flexform: could not install nftables; the link-fault tests will skip"; \
	fi

test: $(STAMP) system-deps
	@$(BIN)/python -m pytest $(PYTEST_JOBS) $(PYTEST_ARGS)

bench: $(STAMP)
	@$(BIN)/flexform bench controller --wait-idle 1 --json docs/bench-controller.json
	@$(BIN)/flexform bench stack --wait-idle 1 --json docs/bench-stack.json
	@$(BIN)/flexform bench secure --wait-idle 1 --json docs/bench-secure.json
	@$(BIN)/flexform bench scale --wait-idle 1 --json docs/bench-scale.json

lint: $(STAMP)
	@$(BIN)/ruff check .

clean-runs:
	rm -rf runs/
