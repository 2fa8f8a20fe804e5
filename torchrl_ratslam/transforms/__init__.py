"""RatSLAMTransform, TopologyGraph and the pre-mapping helper.

Example:
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl_ratslam.envs import BatchedMazeEnv
    >>> from torchrl_ratslam.transforms import RatSLAMTransform
    >>> env = TransformedEnv(BatchedMazeEnv(batch_size=1, layout="blodgett"), RatSLAMTransform("maze"))
    >>> sorted(k for k in env.observation_spec.keys() if "mask" in k)
    ['action_mask', 'known_action_mask', 'possible_action_mask']
"""

from torchrl_ratslam.transforms.premap import find_ratslam_transform, premap
from torchrl_ratslam.transforms.ratslam_transform import RatSLAMTransform
from torchrl_ratslam.transforms.topology_graph import MaxNodesExceeded, TopologyGraph

__all__ = ["MaxNodesExceeded", "RatSLAMTransform", "TopologyGraph", "find_ratslam_transform", "premap"]
