# greedy over the action mask, ties broken uniformly at random
name: greedy
tau: null
mask_key: action_mask
seed: null               # null: the run's seed (agent / row b: seed + b)
