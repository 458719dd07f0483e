"""The compiled C++ reference loop (benchmarks/cpp/dvs_loop.cpp, jdvs.reference_cpp)
runs jdvs's loop: the same joint angles, step by step. Skipped where no C++
compiler or Eigen is found (``pip install -e '.[bench]'`` brings Eigen)."""

import pytest

from jdvs import batch as bt
from jdvs import bench, reference_cpp


def test_the_cpp_loop_follows_jdvss_trajectory():
    b = bt.build(bench.cpp_loop_config())
    try:
        info = reference_cpp.build(b.model.n, int(b.scenario.targets.shape[1]))
    except reference_cpp.Unavailable as err:
        pytest.skip(str(err))
    assert len(b.members) == 1  # the member the C++ loop copies is the whole batch
    check = bench.reference_check(b, info["binary"], 600)
    assert check["status"] == "ok" and check["q_travel_rad"] > 1e-2  # it moves
    assert check["max_abs_q_error_rad"] < 1e-9
