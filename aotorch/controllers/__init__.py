"""Control laws, registered by name with their config schema.

A new law is one module here (its class and its schema dataclass), one file ``conf/controller/<name>.yaml``
(``defaults: [<name>_schema, _self_]``) and one line in :data:`CONTROLLERS`; the config layer registers the
schema in Hydra's ConfigStore, validates its fields and builds the law through :func:`build_controller`.
"""
from __future__ import annotations

from typing import Any, NamedTuple

from .base import Controller
from .etkf import ETKF, ETKFConfig
from .integrator import Integrator, IntegratorConfig
from .kalman import KalmanFilter, KFConfig
from .layered import layered_form
from .letkf import LETKF, LETKFConfig
from .lowrank import LowRankKF, LRKFConfig
from .none import OpenLoop, OpenLoopConfig


class Law(NamedTuple):
    cls: type[Controller]
    schema: type


CONTROLLERS: dict[str, Law] = {
    "none": Law(OpenLoop, OpenLoopConfig),
    "integrator": Law(Integrator, IntegratorConfig),
    "kf": Law(KalmanFilter, KFConfig),
    "etkf": Law(ETKF, ETKFConfig),
    "letkf": Law(LETKF, LETKFConfig),
    "lrkf": Law(LowRankKF, LRKFConfig),
}


def build_controller(plant, cfg: Any, *, model=None, seed: int = 0) -> Controller:
    """The control law of the validated config ``cfg`` (an instance of a registered schema) for ``plant``.

    ``model``: the run's shared TurbulenceModel, required by the Kalman-type laws (``Law.cls.needs_model``).
    Raises ValueError for an unregistered law or a missing model.
    """
    law = CONTROLLERS.get(getattr(cfg, "name", None))
    if law is None or not isinstance(cfg, law.schema):
        raise ValueError(f"cfg must be an instance of a registered law schema ({', '.join(CONTROLLERS)}), "
                         f"got {type(cfg).__name__}")
    if law.cls.needs_model:
        if model is None:
            raise ValueError(f"model: the {cfg.name} law needs the run's turbulence model")
        cls = law.cls
        if getattr(model, "layered", False):
            cls = layered_form(cls)
            if cls is None:
                raise ValueError(f"model: the {cfg.name} law has no form on the layered state")
        return cls(plant, cfg, model=model, seed=seed)
    return law.cls(plant, cfg, seed=seed)
