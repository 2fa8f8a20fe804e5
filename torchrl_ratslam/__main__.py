"""``python -m torchrl_ratslam``: the main job, latent against direct learning on the Tolman maze (5.3).

``python -m torchrl_ratslam`` runs ``+experiment=latent_vs_direct`` (Dyna-DSR, epsilon-greedy, 30
simulations per arm, RatSLAM states) when the command line selects no experiment; any other
``+experiment=NAME`` and every hydra override work as with ``python -m torchrl_ratslam.train``, which
without an experiment runs a plain rewarded training run. ``+experiment=tune`` is RatSLAM parameter tuning:
the rest of the command line goes to ``python -m torchrl_ratslam.tune`` (``conf/tune.yaml``);
``+experiment=multisession`` runs a multisession study (``python -m torchrl_ratslam.multisession``).
``+experiment=suite`` runs the whole of chapter 5, all five experiments on both mazes, as one hydra
multirun (``conf/suite.yaml``: one sweep point per file of ``conf/chapter5/``, all in ``multirun/suite/``).
"""

import sys

from torchrl_ratslam.train import main as train_main

DEFAULT_EXPERIMENT = "latent_vs_direct"


def with_default_experiment(argv: list[str]) -> list[str]:
    """``argv`` with ``+experiment=latent_vs_direct`` added unless it selects an experiment (or asks for
    hydra's help / info).

    Example:
        >>> with_default_experiment(["env=blodgett"])
        ['+experiment=latent_vs_direct', 'env=blodgett']
        >>> with_default_experiment(["+experiment=doors"])
        ['+experiment=doors']
    """
    keys = [a.split("=", 1)[0].lstrip("+~") for a in argv]
    own = ("--help", "-h", "--hydra-help", "--info", "--cfg", "-c", "--config-name", "-cn")
    if "experiment" in keys or any(a.split("=", 1)[0] in own for a in argv):
        return list(argv)
    return [f"+experiment={DEFAULT_EXPERIMENT}", *argv]


#: experiments that are apps of their own (not RL training runs): name -> module with a hydra ``main``
OTHER_APPS = {"tune": "torchrl_ratslam.tune", "multisession": "torchrl_ratslam.multisession"}


def other_app(argv: list[str]) -> tuple[str, list[str]] | None:
    """``(module, arguments)`` when ``argv`` selects ``+experiment=tune`` or ``+experiment=multisession``
    (:data:`OTHER_APPS`), else None.

    Example:
        >>> other_app(["-m", "+experiment=tune", "tune.tours=[lab_eight]"])
        ('torchrl_ratslam.tune', ['-m', 'tune.tours=[lab_eight]'])
        >>> other_app(["+experiment=doors"]) is None
        True
    """
    for name, module in OTHER_APPS.items():
        picked = [a for a in argv if a.lstrip("+") == f"experiment={name}"]
        if picked:
            return module, [a for a in argv if a not in picked]
    return None


#: experiments that are hydra configs of their own (a primary config in ``conf/``): name -> config name
OTHER_CONFIGS = {"suite": "suite"}


def other_config(argv: list[str]) -> list[str] | None:
    """``argv`` for the primary config of ``+experiment=suite`` (:data:`OTHER_CONFIGS`), else None.

    Example:
        >>> other_config(["+experiment=suite", "hydra/launcher=joblib"])
        ['--config-name', 'suite', 'hydra/launcher=joblib']
        >>> other_config(["+experiment=doors"]) is None
        True
    """
    for name, config in OTHER_CONFIGS.items():
        picked = [a for a in argv if a.lstrip("+") == f"experiment={name}"]
        if picked:
            return ["--config-name", config, *(a for a in argv if a not in picked)]
    return None


def main() -> None:
    suite = other_config(sys.argv[1:])
    if suite is not None:
        sys.argv = [sys.argv[0], *suite]
        train_main()
        return
    app = other_app(sys.argv[1:])
    if app is not None:
        import importlib

        module, argv = app
        sys.argv = [sys.argv[0], *argv]
        importlib.import_module(module).main()
        return
    sys.argv = [sys.argv[0], *with_default_experiment(sys.argv[1:])]
    train_main()


if __name__ == "__main__":
    main()
