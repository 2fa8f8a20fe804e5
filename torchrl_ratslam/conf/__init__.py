"""Hydra configuration groups shipped with the package (env, ratslam, agent, policy) and train.yaml."""
