# Two commands do all the set-up: `make demo` and `make test`.
# Both create .venv and install what they need first.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch==2.13.0 is pinned exactly: pip takes the CPU build that lies on disk here
# (anything looser pulls a multi-GB CUDA build).
TORCH := torch==2.13.0
STAMP := $(VENV)/.installed
WEB_STAMP := clients/web/node_modules/.installed

.PHONY: demo test install web clean model offline-model

install: $(STAMP) $(if $(wildcard clients/web/package.json),$(WEB_STAMP))

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e '.[test]'
	touch $@

web: $(WEB_STAMP)

$(WEB_STAMP): clients/web/package.json clients/web/package-lock.json
	cd clients/web && npm ci --no-audit --no-fund --loglevel=error
	touch $@

demo: install
	$(BIN)/bodyformer demo

test: install
	$(BIN)/python -m pytest -q -ra

# Rebuild the bundled checkpoint from the mocap (long: corpus, features, training).
model: install
	bash model/assets/train_bundled.sh

# The offline (paper) model beside it, for `bodyformer eval --offline-checkpoint` (needs `make model`'s cache).
offline-model: install
	bash model/assets/train_offline.sh

clean:
	rm -rf $(VENV) clients/web/node_modules
