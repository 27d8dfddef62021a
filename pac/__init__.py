"""pac: partitioned adaptive control of AUV heading, or of any linear-Gaussian model family
(docs/models.md) (Lainiotis partitioning).

In Python or Jupyter::

    import pac

    sim = pac.simulate("sim1", mc=20)      # a built-in name, a TOML path or a Scenario
    sim.to_dataframe()                     # one row per (run, tick, hypothesis)
    sim.ticks_dataframe()                  # one row per (run, tick)
    pac.figures.model_selection(sim)       # a matplotlib Figure, shown inline
    sim.save("out/sim1"); pac.load("out/sim1")

The names below are imported on first use (PEP 562): every role process imports ``pac``
first, so ``import pac`` itself loads nothing else (no numpy, matplotlib or pandas).
"""

TYPE_CHECKING = False  # typing stays unimported; mypy reads the block below by this name
if TYPE_CHECKING:
    from pac.core.linear_model import LinearModel
    from pac.core.scenario import Scenario
    from pac.core.scenario import load as load_scenario
    from pac.engine import figures
    from pac.engine.result import Simulation, load
    from pac.engine.simulate import simulate

    __version__: str

#: name -> (module, attribute; None for the module itself)
_LAZY: dict[str, tuple[str, str | None]] = {
    "simulate": ("pac.engine.simulate", "simulate"),
    "load": ("pac.engine.result", "load"),
    "Simulation": ("pac.engine.result", "Simulation"),
    "Scenario": ("pac.core.scenario", "Scenario"),
    "LinearModel": ("pac.core.linear_model", "LinearModel"),
    "load_scenario": ("pac.core.scenario", "load"),
    "figures": ("pac.engine.figures", None),
}

__all__ = ["LinearModel", "Scenario", "Simulation", "__version__", "figures", "load",
           "load_scenario", "simulate"]


def __getattr__(name: str) -> object:
    value: object
    if name == "__version__":
        from importlib.metadata import version

        value = version("pac")
    elif name in _LAZY:
        import importlib

        module, attribute = _LAZY[name]
        value = importlib.import_module(module)
        if attribute is not None:
            value = getattr(value, attribute)
    else:
        raise AttributeError(f"module 'pac' has no attribute {name!r}")
    globals()[name] = value  # once: later look-ups do not come here
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
