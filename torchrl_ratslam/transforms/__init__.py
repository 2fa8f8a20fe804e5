"""torchrl_ratslam.transforms"""
