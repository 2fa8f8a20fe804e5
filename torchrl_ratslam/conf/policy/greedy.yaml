# greedy over the action mask, ties broken uniformly at random
name: greedy
tau: null
mask_key: action_mask
seed: 0
