# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
#   course:
#     chapter: ch99
#     checks: toy_checks
# ---

# %% [markdown]
# # Chapter 99: a toy chapter
#
# Two exercises, small enough to grade in seconds.

# %%
from toy_checks import check

# %% [markdown]
# **Exercise 1.** Write `square(x)`.


# %%
# EXERCISE square
def square(x):
    """x times x."""
    # BEGIN SOLUTION
    return x * x
    # END SOLUTION


# %%
check("square", square)

# %% [markdown]
# **Exercise 2.** Write `add(a, b)`.


# %%
# EXERCISE add
def add(a, b):
    """a plus b."""
    # BEGIN SOLUTION
    total = a
    total += b
    return total
    # END SOLUTION


# %%
check("add", add)
