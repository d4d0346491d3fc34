# make run   - the main job: new people from the trained gDNA model, walking, in out/
# make lint  - ruff check and ruff format --check (CI runs it before the tests)
# make test  - the test suite (what CI runs), the slowest tests listed at the end
# make test-fast  - the tests that run no notebook and train nothing in a subprocess (edit-test loop)
# make test-float - the tests that compare floating-point results across processes, threads or
#              runs, under PyTorch's scalar kernels (ATEN_CPU_CAPABILITY=default): another CPU path
# make bench - the benchmark (ratios measured in one process)
# make release - regenerate the student notebooks in chapters/ from solutions/
# make grade NB=path/to/notebook.ipynb - grade one notebook
# make book  - the course as a static web site in out/book/ (BOOK_FULL=1: student mode); builds only
# make book-check - the built book checked in headless Chromium (Chromium: make book-deps)
# make book-deps - Chromium for the book's browser check (Debian's package, as root)
# make readme-picture - the main job, then the README's picture (book/images/people.png) cut from it
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install run lint test test-fast test-float bench release grade book book-deps clean

$(STAMP): requirements.txt pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e .
	$(PY) -c "import avatarlib.extensions as k; k.main()"  # the fused C++ kernels
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(PY) -m pipeline run --out out

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# two workers, a test file each at a time (pytest-xdist): one grades the chapters while the other
# runs the rest
XDIST := -n 2 --dist loadfile

test: $(STAMP)
	$(PY) -m pytest $(XDIST) --durations=15

test-fast: $(STAMP)
	$(PY) -m pytest $(XDIST) -m "not slow" --durations=10

test-float: $(STAMP)
	ATEN_CPU_CAPABILITY=default $(PY) -m pytest -m float_compare

bench: $(STAMP)
	$(PY) -m benchmarks

release: $(STAMP)
	$(PY) -m course release

grade: $(STAMP)
	$(PY) -m course grade $(NB)

book: $(STAMP)
	$(PY) book/build.py

.PHONY: book-check readme-picture
book-check: $(STAMP)
	$(PY) book/browser_check.py out/book

readme-picture: $(STAMP)
	$(PY) -m pipeline run --out out
	$(PY) book/readme_picture.py out/gdna_samples.png book/images/people.png

book-deps:
	command -v chromium >/dev/null || (apt-get update -q && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium)

clean:
	rm -rf out .pytest_cache
