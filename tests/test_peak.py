"""The matrix-peak probe and the compute shares that ``bench --json`` reports."""

from __future__ import annotations

import numpy as np
import pytest

from efficientfuser.deploy.peak import compute_shares, gmac_per_s, matmul_runner
from efficientfuser.deploy.profile import macs_of_call


@pytest.mark.parametrize("threads", [1, 2])
def test_the_peak_probe_computes_the_product_it_times(threads):
    run, x, w = matmul_runner(threads, size=64)
    np.testing.assert_allclose(run(), x @ w, rtol=1e-5)


def test_a_rate_is_macs_over_time():
    assert gmac_per_s(512**3, 1.0) == pytest.approx(134.2, abs=0.05)  # 134.2 M MACs in 1 ms


def test_the_shares_are_each_rate_over_the_peak_on_all_cores():
    # a 512-cube product in 1.3 ms on one thread and 0.65 on two: 103.2 and 206.5 GMAC/s
    shares = compute_shares(
        {1: 1.3, 2: 0.65}, 512, our_macs=515_000_000, our_ms=8.0, ref_macs=17_050_000_000, ref_ms=82.0
    ).as_dict()
    assert shares["peak_gmac_s"] == {"1": 103.2, "2": 206.5}
    assert shares["efficientfuser_gmac_s"] == 64.4
    assert shares["reference_gmac_s"] == 207.9
    assert shares["efficientfuser_share_of_peak"] == pytest.approx(64.375 / 206.5, abs=1e-3)
    assert shares["reference_share_of_peak"] == pytest.approx(207.93 / 206.5, abs=1e-3)
    assert shares["macs_ratio"] == pytest.approx(0.0302, abs=1e-4)
    # the latency ratio is the MAC ratio over the ratio of the shares
    ratio = shares["macs_ratio"] * shares["reference_share_of_peak"] / shares["efficientfuser_share_of_peak"]
    assert ratio == pytest.approx(8.0 / 82.0, rel=5e-3)


def test_the_macs_of_any_module_count_its_products():
    import torch

    layer = torch.nn.Linear(32, 16)
    assert macs_of_call(layer, (torch.zeros(4, 32),)) == 4 * 32 * 16
