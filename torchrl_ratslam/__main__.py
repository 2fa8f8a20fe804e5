"""``python -m torchrl_ratslam``: the main job, latent against direct learning on the Tolman maze (5.3).

``python -m torchrl_ratslam`` runs ``+experiment=latent_vs_direct`` (Dyna-DSR, epsilon-greedy, 30
simulations per arm, RatSLAM states) when the command line selects no experiment; any other
``+experiment=NAME`` and every hydra override work as with ``python -m torchrl_ratslam.train``, which
without an experiment runs a plain rewarded training run. ``+experiment=tune`` is RatSLAM parameter tuning:
the rest of the command line goes to ``python -m torchrl_ratslam.tune`` (``conf/tune.yaml``).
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
    if "experiment" in keys or any(
        a in ("--help", "-h", "--hydra-help", "--info", "--cfg", "-c") for a in argv
    ):
        return list(argv)
    return [f"+experiment={DEFAULT_EXPERIMENT}", *argv]


def tune_arguments(argv: list[str]) -> list[str] | None:
    """The arguments for ``python -m torchrl_ratslam.tune`` when ``argv`` selects ``+experiment=tune``,
    else None.

    Example:
        >>> tune_arguments(["-m", "+experiment=tune", "tune.tours=[lab_eight]"])
        ['-m', 'tune.tours=[lab_eight]']
        >>> tune_arguments(["+experiment=doors"]) is None
        True
    """
    picked = [a for a in argv if a.lstrip("+") == "experiment=tune"]
    return [a for a in argv if a not in picked] if picked else None


def main() -> None:
    tune_argv = tune_arguments(sys.argv[1:])
    if tune_argv is not None:
        from torchrl_ratslam.tune import main as tune_main

        sys.argv = [sys.argv[0], *tune_argv]
        tune_main()
        return
    sys.argv = [sys.argv[0], *with_default_experiment(sys.argv[1:])]
    train_main()


if __name__ == "__main__":
    main()
