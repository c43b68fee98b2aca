# topic-rl: `make demo` (the main job), `make test`, `make setup` (both call setup).
PY := .venv/bin/python
SUITE ?= mini

.PHONY: setup test test-slow demo demos-full lint bench

setup:
	@bash tools/setup.sh

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

demo: setup
	$(PY) tools/make_demos.py --suite envs/$(SUITE).yaml
	$(PY) recipes/grid.py --config-name demo suite=$(SUITE) $(ARGS)

demos-full: setup
	$(PY) tools/make_demos.py --suite envs/fsail15.yaml

lint: setup
	$(PY) -m ruff check topic_rl tools tests recipes
