"""Issue 35: ``drl:backend=onnx`` (or ``openvino``) with its packages missing or broken gave a
traceback (torch's "Module onnx is not installed!", or the runtime's own ImportError); now one
message naming the package, why (not installed / the import's error) and the install command."""

from __future__ import annotations

import sys

import pytest

from deepexplore.policy.export import backend_available, check_backend_packages, make_runner


def _broken(monkeypatch, tmp_path, package: str) -> None:
    """``package`` installed but failing on import, as a wheel with a missing shared library does."""
    (tmp_path / package).mkdir()
    (tmp_path / package / "__init__.py").write_text(
        f'raise ImportError("lib{package}.so.1: cannot open shared object file")\n')
    for name in [m for m in sys.modules if m == package or m.startswith(package + ".")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(str(tmp_path))


@pytest.mark.parametrize("package", ["onnx", "onnxruntime"])
def test_a_missing_package_names_itself_and_the_install_command(monkeypatch, package):
    monkeypatch.setitem(sys.modules, package, None)  # import raises ModuleNotFoundError
    with pytest.raises(ValueError, match=rf"backend 'onnx' needs the {package} package, which is not installed: "
                                         r"pip install 'deepexplore\[fast\]'$"):
        make_runner(object(), "onnx")
    assert not backend_available("onnx")


@pytest.mark.parametrize("package", ["onnx", "onnxruntime"])
def test_a_broken_package_gives_its_import_error_and_the_reinstall_command(monkeypatch, tmp_path, package):
    _broken(monkeypatch, tmp_path, package)
    with pytest.raises(ValueError, match=rf"needs the {package} package, which is installed but cannot be imported "
                                         rf"\(ImportError: lib{package}.so.1: cannot open shared object file\); "
                                         r"reinstall it: pip install --force-reinstall"):
        check_backend_packages("onnx")


def test_openvino_without_onnx_is_named_too(monkeypatch):
    """Both runtimes run a graph that torch.onnx.export writes with the onnx package."""
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(ValueError, match="needs the onnx package, which is not installed"):
        make_runner(object(), "openvino-dense")
    assert not backend_available("openvino")


def test_benchmark_with_a_broken_runtime_is_refused_with_rc_2_before_any_episode(monkeypatch, tmp_path, capsys):
    import deepexplore.bench.pool as bench_pool
    from deepexplore.cli import main

    _broken(monkeypatch, tmp_path, "onnxruntime")
    monkeypatch.setattr(bench_pool, "_run_job", lambda job: pytest.fail("an episode ran"))
    assert main(["benchmark", "--maps", "generated", "--n", "1", "--planners", "drl:backend=onnx,precision=fp32",
                 "--max-steps", "3"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1
    assert err.startswith("error: DRL planner backend 'onnx' needs the onnxruntime package, which is installed but "
                          "cannot be imported (ImportError: libonnxruntime.so.1")


def test_an_exported_backend_runs_fp32_where_auto_would_pick_int8(monkeypatch):
    """On a CPU with VNNI, precision "auto" means int8 for the torch backend; the exported
    runtimes run fp32 only, so there "auto" is fp32 and only an explicit int8 is refused."""
    import deepexplore.planners.drl as drl
    import deepexplore.policy.export as export

    monkeypatch.setattr(drl, "resolve_precision", lambda p, inference=True: "int8" if p == "auto" else p)
    monkeypatch.setattr(export, "make_runner", lambda policy, backend, threads=1: policy)
    assert drl.DRLPlanner(backend="onnx", precision="auto").precision == "fp32"
    assert drl.DRLPlanner(precision="auto").precision == "int8"
    assert drl.DRLPlanner().precision == "fp32"  # the default: int8 blurs the cost-to-go feature
    with pytest.raises(ValueError, match="runs fp32, not int8"):
        drl.DRLPlanner(backend="onnx", precision="int8")
