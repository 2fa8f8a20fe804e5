# Dyna-DSR (DESIGN.md section 6): SR MLP per action (n-64-64-n, tanh), reward model, soft target update
name: dyna_dsr
gamma: 0.9
lr: 0.001
tau: 0.01
hidden: 64
reward_model: mlp        # mlp (CoBeL-RL demos) | linear (Q = psi . w)
ignore_terminal: true    # CoBeL-RL default: bootstrap even at the goal
follow_up_state: false
dtype: float32           # float64 as in the thesis
grow: true
replay_batch_size: 32
replays_per_step: 1
memory: table            # table (n x 4 memory) | fifo
memory_capacity: 10000
seed: 0
max_nodes: 64
