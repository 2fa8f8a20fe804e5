# Tabular successor representation (thesis Eq. 2.25-2.26)
name: tabular_sr
gamma: 0.9
alpha: null              # null: TabularSR's own default (0.1)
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
