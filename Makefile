# make run   - the main job: new people from the trained gDNA model, walking, in out/
# make lint  - ruff check and ruff format --check (CI runs it before the tests)
# make test  - the test suite (what CI runs)
# make bench - the benchmark (ratios measured in one process)
# make release - regenerate the student notebooks in chapters/ from solutions/
# make grade NB=path/to/notebook.ipynb - grade one notebook
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install run lint test bench release grade clean

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(PY) -m pipeline run --out out

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) -m benchmarks

release: $(STAMP)
	$(PY) -m course release

grade: $(STAMP)
	$(PY) -m course grade $(NB)

clean:
	rm -rf out .pytest_cache
