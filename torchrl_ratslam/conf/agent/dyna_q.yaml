# Dyna-Q baseline (CoBeL-RL): tabular Q, online + replayed updates from the (state, action) memory
name: dyna_q
gamma: 0.9
alpha: null              # null: DynaQ's own default (0.9)
ignore_terminal: false
dtype: float32
grow: true
replay_batch_size: 32
replays_per_step: 1
memory: table
replay_states: known     # known | all (max_nodes states, CoBeL-RL)
unvisited_terminal: false
seed: null               # null: the run's seed (agent / row b: seed + b)
max_nodes: 64
