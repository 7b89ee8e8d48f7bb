"""Box-ground friction backends of the plant: MuJoCo contact (None) or an FMU."""
from __future__ import annotations

from pathlib import Path

from kinopush.scenario import Scenario, ScenarioError


def friction_model_for(sc: Scenario):
    """Return None for MuJoCo friction, else an FmuFriction for the scenario's FMU.

    Errors (missing file, not an FMU, missing variables, bad parameters) become
    ScenarioError on ``plant.fmu`` / ``plant.*`` so the CLI exits 2 naming the field.
    """
    if sc.plant.friction != "fmu" or not sc.box.enabled:
        return None
    from kinopush.fmu.build import ensure_fmu
    from kinopush.fmu.friction import FmuFriction, FmuInterfaceError, FrictionConfigError, FrictionParams

    if sc.plant.fmu:
        path = Path(sc.plant.fmu)
        if not path.is_absolute() and sc.source:
            path = Path(sc.source).parent / path
    else:
        path = ensure_fmu()
    l, w, h = sc.box.size
    mu_k = sc.box.mu_ground
    try:
        params = FrictionParams(mu_s=sc.plant.mu_static or 1.2 * mu_k, mu_k=mu_k,
                                v_stribeck=sc.plant.v_stribeck, v_eps=1e-3, c_visc=sc.plant.c_viscous,
                                length=l, width=w, height=h)
    except FrictionConfigError as exc:
        raise ScenarioError(f"plant.{exc.field}", exc.value, exc.allowed) from None
    try:
        return FmuFriction(path=path, params=params, dt=sc.plant.dt / sc.plant.substeps)
    except FmuInterfaceError as exc:
        raise ScenarioError("plant.fmu", str(path), f"a BoxFriction-compatible FMU: {exc}") from None
    except FrictionConfigError as exc:
        raise ScenarioError(f"plant.{exc.field}", exc.value, exc.allowed) from None
