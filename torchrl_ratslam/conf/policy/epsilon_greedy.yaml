# epsilon-greedy over the action mask (thesis eps = 0.3); tau: true exploration (null = off)
name: epsilon_greedy
epsilon: 0.3
tau: null
mask_key: action_mask
seed: null               # null: the run's seed (agent / row b: seed + b)
