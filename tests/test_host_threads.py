"""While an optimiser drives the device, the host's BLAS keeps to one thread (its helper
threads would spin on the cores PoCL computes on), and the limit is lifted only when the
last optimisation running side by side ends."""

import threading

import numpy as np
from threadpoolctl import threadpool_info

from service.compute.host_threads import one_blas_thread
from service.compute.registration import lbfgs


def blas_threads() -> set[int]:
    return {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}


def test_an_optimisation_runs_with_one_blas_thread_and_restores_the_count():
    before = blas_threads()
    seen = []

    def fun(z):
        seen.append(blas_threads())
        return float(z @ z), 2 * z

    converged, _ = lbfgs(fun, np.ones(5), lambda z: None, 20, 1e-12)
    assert converged and seen and all(s == {1} for s in seen)
    assert blas_threads() == before


def test_side_by_side_the_limit_holds_until_the_last_one_ends():
    before = blas_threads()
    first_in, second_in, first_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def first():
        with one_blas_thread():
            first_in.set()
            second_in.wait(10)
        first_out.set()

    def second():
        first_in.wait(10)
        with one_blas_thread():
            second_in.set()
            first_out.wait(10)
            seen["after the first left"] = blas_threads()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert seen["after the first left"] == {1}
    assert blas_threads() == before
