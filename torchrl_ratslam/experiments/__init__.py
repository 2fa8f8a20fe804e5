"""torchrl_ratslam.experiments"""
