# `make test` and `make demo` create and reuse the virtual environment in .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo lint bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks
	$(PY) -m pytest -q -n 2 --dist loadscope

# The main job: simulate sorties, extract foothold patches, train three models, evaluate them
# on five conditions, navigate the sunny site and write demo-output/report.html (13-22
# minutes on 2 cores, idle, as fast as the host is that day; docs/benchmarks.md).
demo: $(STAMP)
	$(VENV)/bin/anomalynav demo --out demo-output

lint: $(STAMP)
	$(VENV)/bin/ruff check src tests benchmarks

bench: $(STAMP)
	$(PY) benchmarks/bench_modalities.py
	$(PY) benchmarks/bench_train.py
	$(PY) benchmarks/bench_sim.py
	$(PY) benchmarks/bench_extract.py
	$(PY) benchmarks/bench_inference.py
	$(PY) benchmarks/bench_pixel_auroc.py

clean:
	rm -rf $(VENV) demo-output .pytest_cache
