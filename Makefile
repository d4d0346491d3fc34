# make run   - the main job: new people from the trained gDNA model, walking, in out/
# make lint  - ruff check and ruff format --check (CI runs it before the tests)
# make test  - the test suite (what CI runs)
# make bench - the benchmark (ratios measured in one process)
# make release - regenerate the student notebooks in chapters/ from solutions/
# make grade NB=path/to/notebook.ipynb - grade one notebook
# make book  - the course as a static web site in out/book/ (BOOK_FULL=1: student mode), then
#              checked in headless Chromium
# make book-deps - Chromium for the book's browser check (Debian's package, as root)
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install run lint test bench release grade book book-deps clean

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	$(PY) -c "import avatarlib.fast_snarf_kernel as k; k.main()"  # the fused search kernel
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

book: $(STAMP)
	$(PY) book/build.py
	$(PY) book/browser_check.py out/book

book-deps:
	command -v chromium >/dev/null || (apt-get update -q && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium)

clean:
	rm -rf out .pytest_cache
