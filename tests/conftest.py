"""Run the outcome tests under other co-simulation settings.

``pytest tests/test_scenarios.py --coupling jacobi --mapper-command motor_pd
--controller-latency 0.01`` runs every scenario a test module loads (through its
``load_scenario``) with ``run.coupling``, ``mapper.command`` and ``controller.latency``
overridden; without the options nothing changes.
"""
import pytest


def pytest_addoption(parser):
    parser.addoption("--coupling", choices=("gauss-seidel", "jacobi"), default=None,
                     help="override run.coupling of the scenarios the tests load")
    parser.addoption("--mapper-command", choices=("torque", "motor_pd"), default=None,
                     help="override mapper.command of the scenarios the tests load")
    parser.addoption("--controller-latency", type=float, default=None, metavar="S",
                     help="override controller.latency (s) of the scenarios the tests load")


@pytest.fixture(scope="module", autouse=True)
def _scenario_variant(request):
    over = {}
    if request.config.getoption("--coupling"):
        over["run"] = {"coupling": request.config.getoption("--coupling")}
    if request.config.getoption("--mapper-command"):
        over["mapper"] = {"command": request.config.getoption("--mapper-command")}
    if request.config.getoption("--controller-latency") is not None:
        over["controller"] = {"latency": request.config.getoption("--controller-latency")}
    load = getattr(request.module, "load_scenario", None)
    if not over or load is None:
        yield
        return

    def load_variant(*args, **kw):
        return load(*args, **kw).with_overrides(**over)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(request.module, "load_scenario", load_variant)
        yield
