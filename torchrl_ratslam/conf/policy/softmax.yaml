# softmax over Q with inverse temperature beta (thesis: 5 Blodgett, 10 Tolman)
name: softmax
beta: 5.0
tau: null
mask_key: action_mask
seed: null               # null: the run's seed (agent / row b: seed + b)
