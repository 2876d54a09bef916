# The two set-up commands of the README: `make demo` (the main job) and `make test`.
# Both install what they need first (scripts/setup.sh).
.PHONY: setup demo test test-fast bench

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/finevln demo

test: setup
	.venv/bin/python -m pytest -q --durations=25

test-fast: setup
	.venv/bin/python -m pytest -q -m "not slow"

bench: setup
	for b in benchmarks/*.py; do .venv/bin/python $$b || exit 1; done
