"""torchrl_ratslam.envs"""
