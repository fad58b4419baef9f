"""VIIK_PROVIDERS: the onnxruntime execution providers, checked at load and shown where operators look."""

import pytest

from tests.test_service import call


def test_providers_in_use_are_shown_and_unknown_ones_refused(engine, tiny_model_dir):
    from viik.inference import Engine
    from viik.service import Settings

    assert call(engine, "GET", "/v1/model").json()["serving"]["providers"] == ["CPUExecutionProvider"]
    with pytest.raises(ValueError, match="NoSuchExecutionProvider"):
        Engine(tiny_model_dir, threads=1, providers=("NoSuchExecutionProvider", "CPUExecutionProvider"))
    assert Settings(providers=" CUDAExecutionProvider, CPUExecutionProvider ").provider_list == (
        "CUDAExecutionProvider", "CPUExecutionProvider")


def test_the_metrics_name_the_providers(tiny_model_dir):
    """A server that loads its own engine reports the providers in /metrics."""
    import urllib.request

    from viik.server_process import ServerProcess

    with ServerProcess(tiny_model_dir, env={"VIIK_LOG_REQUESTS": "false", "VIIK_CHECK_PROCESSES": "1"}) as server:
        text = urllib.request.urlopen(f"{server.url}/metrics", timeout=10).read().decode()
    assert 'viik_onnxruntime_info{providers="CPUExecutionProvider"} 1.0' in text


def test_the_gpu_benchmark_measures_the_cpu_path_and_says_why_there_is_no_gpu_row():
    """On a machine without onnxruntime-gpu (this one, CI) bench.gpu measures the CPU rows only
    and names the reason; the same command on a GPU machine adds the CUDA rows beside them."""
    import onnxruntime as ort

    from bench.gpu import CPU, provider_lists

    lists, reason = provider_lists()
    assert lists[0] == CPU
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        assert lists == [CPU] and "onnxruntime" in reason
    else:
        assert reason is None or "nvidia-smi" in reason
