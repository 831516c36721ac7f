"""Shared fixtures of the SafePicking tests: the primitive object set and tiny generated piles (real MuJoCo drops)."""

import dataclasses

import pytest

from skills.safepicking import piles as sp


@pytest.fixture(scope="session")
def oset():
    return sp.object_set("primitives")


@pytest.fixture(scope="session")
def tiny_piles(oset):
    """``tiny_piles(n, n_obj)``: {pile id: Pile} of piles 0..n-1 with ``n_obj`` primitives each (seed 0, one thread);
    each size is generated once per test session."""
    made = {}

    def make(n: int, n_obj: int):
        if (n, n_obj) not in made:
            params = dataclasses.replace(sp.DEFAULT_PARAMS, objects_per_pile=n_obj)
            made[n, n_obj] = sp.from_result(sp.generate(oset, range(n), seed=0, params=params, nthread=1))
        return made[n, n_obj]

    return make
