# inhibition-greedy (thesis Eq. 5.1-5.2): with prob. epsilon softmax(beta * I[s]), else greedy;
# I[s, a] = inhibition after choosing, then I <- decay * I
name: inhibition_greedy
epsilon: 0.3
beta: 5.0
inhibition: -5.0
decay: 0.98
tau: null
mask_key: action_mask
seed: null               # null: the run's seed (agent / row b: seed + b)
max_nodes: 64
