"""Check functions of each chapter, used by the notebooks' check cells and by the grader."""
