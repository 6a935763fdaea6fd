"""benchmarks.bench_parallel names its results file like the other GPU results (…_gpu_h100.json)."""

import types

import pytest

from benchmarks.bench_parallel import _file_tag


@pytest.mark.parametrize("platform, kind, tag", [
    ("gpu", "NVIDIA H100 80GB HBM3", "gpu_h100"),
    ("gpu", "NVIDIA H200", "gpu_h200"),
    ("gpu", "NVIDIA A100-SXM4-40GB", "gpu_a100"),
    ("cpu", "cpu", "cpu"),
    ("gpu", "NVIDIA GeForce RTX 4090", "gpu_nvidia_geforce_rtx_4090"),
])
def test_file_tag(platform, kind, tag):
    assert _file_tag(types.SimpleNamespace(platform=platform, device_kind=kind)) == tag
