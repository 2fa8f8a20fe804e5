# Dyna-DSR (docs/agents.md): SR MLP per action (n-64-64-n, tanh), reward model, soft target update
name: dyna_dsr
gamma: 0.9
lr: 0.001
tau: 0.01
hidden: 64
reward_model: mlp        # mlp (CoBeL-RL demos) | linear (Q = psi . w)
ignore_terminal: true    # CoBeL-RL default: bootstrap even at the goal
follow_up_state: false
terminal_target: phi      # ignore_terminal=false only: phi (y = phi(s)) | cobel (phi(s) + gamma phi(s'))
adam_eps: 1.0e-7         # Keras default (thesis); CoBeL-RL's torch backend: 1.0e-8
identical_init: true     # all action networks start from one Glorot draw (CoBeL-RL clone())
dtype: float32           # float64 as in the thesis
grow: true
replay_batch_size: 32
replays_per_step: 1
memory: table            # table (n x 4 memory) | fifo
memory_capacity: 10000
replay_states: known     # table: known (states seen so far) | all (max_nodes states from the first replay, CoBeL-RL)
unvisited_terminal: false  # table: unvisited pairs count as terminal (CoBeL-RL)
seed: null               # null: the run's seed (agent / row b: seed + b)
max_nodes: 64
