"""The thesis's chapter-5 results, as the numbers and claims a run is compared with (docs/experiments.md).

Example:
    >>> THESIS["latent_vs_direct"]["tolman"]["stabilisation"]
    {'latent': 15, 'direct': 40}
    >>> THESIS["single_vs_timefixed"]["blodgett"]["greedy_run"]
    {'latent_st': 9, 'latent_tf': 6}
"""

from __future__ import annotations

__all__ = ["THESIS"]

#: per experiment and maze: the thesis's numbers (trials counted from the reward onset)
THESIS: dict[str, dict[str, dict]] = {
    "latent_vs_direct": {
        "blodgett": {"stabilisation": {"latent": 10, "direct": 20}},
        "tolman": {"stabilisation": {"latent": 15, "direct": 40}},
    },
    "single_vs_timefixed": {
        "blodgett": {"greedy_run": {"latent_st": 9, "latent_tf": 6}},
        "tolman": {"greedy_run": {"latent_st": 14, "latent_tf": 10}},
    },
    "doors": {
        "blodgett": {"claim": "latent learning shows with doors; doors speed up both agents"},
        "tolman": {
            "claim": "latent learning shows with doors; direct agents' latency falls faster than without"
        },
    },
    "policies": {
        "blodgett": {"claim": "softmax and inhibition-greedy reach the goal sooner in pre-exposure"},
        "tolman": {"claim": "softmax and inhibition-greedy reach the goal sooner in pre-exposure"},
    },
    "rewarded_tau": {
        "blodgett": {
            "claim": "tau 0.5 and 1.0 learn alike, tau 0.1 slower; lower tau knows all states later"
        },
        "tolman": {"claim": "tau 1.0 learns optimally around trial 15; lower tau knows all states later"},
    },
}
