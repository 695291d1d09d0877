# The two commands of the README: `make demo` (the main job end to end) and `make test`.
# Both start with `make deps`, the one set-up step (scripts/deps.sh).
SHELL := bash
CARGO ?= cargo

.PHONY: deps build lint test demo soak fuzz clean-deps

deps:
	@scripts/deps.sh
	@scripts/deps_python.sh

# Release binaries into target/release (ciqld, ciql).
build: deps
	$(CARGO) build --release --locked --bins

# Every crate's tests, after the formatting and lint checks (rustfmt.toml; clippy with every
# warning an error), then the Python SDK's (mypy --strict and pytest against a real ciqld).
# The end-to-end tests run the real binaries, so they are built first. Both halves run
# whatever the first gives; the target fails if either failed.
test: deps lint
	$(CARGO) build --locked --bins
	@rust=0; \
	if $(CARGO) nextest --version >/dev/null 2>&1; then \
	  $(CARGO) nextest run --workspace --locked --no-fail-fast || rust=$$?; \
	else \
	  $(CARGO) test --workspace --locked --no-fail-fast || rust=$$?; \
	fi; \
	scripts/test_python.sh || { echo "make test: the Python SDK's tests failed" >&2; exit 1; }; \
	if [ $$rust != 0 ]; then echo "make test: the Rust tests failed" >&2; exit $$rust; fi

lint: deps
	$(CARGO) fmt --all --check
	$(CARGO) clippy --workspace --all-targets --locked -- -D warnings

demo: build
	@scripts/demo.sh

# Not part of `test`: ciqld for SOAK_MINUTES (default 30) per backend under load with faults
# mixed in, PostgreSQL with two workers and a bucket, then SQLite; reports in docs/soak/.
SOAK_MINUTES ?= 30
soak: deps
	$(CARGO) build --locked --release --bins
	SOAK_MINUTES=$(SOAK_MINUTES) target/release/soak --backend postgres --out docs/soak
	SOAK_MINUTES=$(SOAK_MINUTES) target/release/soak --backend sqlite --out docs/soak

# Fuzzing (nightly and cargo-fuzz; not part of `make test`): every target in server/fuzz for
# FUZZ_SECONDS each, from the seeds in server/fuzz/seeds (plus the shared human
# demonstrations for the HDF5 reader, where ../shared has them). The corpus grows in
# target/fuzz-corpus; crashes land in server/fuzz/artifacts/TARGET/.
FUZZ_SECONDS ?= 60
FUZZ_TARGETS := hdf5_file structured_trajectory job_request request_surface
# The human Lift demonstrations (robosuite HDF5) that also seed hdf5_file, where present.
HUMAN_DEMOS ?= ../shared/data/robosuite-lift-iiwa-human
fuzz: deps
	@CIQL_HUMAN_DEMOS=$(HUMAN_DEMOS) scripts/fuzz.sh $(FUZZ_SECONDS) $(FUZZ_TARGETS)

clean-deps:
	rm -rf .deps
