"""torchrl_ratslam.agents"""
