# DQN baseline through torchrl.objectives.DQNLoss (sized by max_nodes, no growth)
name: dqn
gamma: 0.9
lr: 0.001
tau: 0.01
hidden: 64
double_dqn: false
dtype: float32
replay_batch_size: 32
replays_per_step: 1
memory: table
replay_states: known     # known | all (max_nodes states, CoBeL-RL)
unvisited_terminal: false
seed: null               # null: the run's seed (agent / row b: seed + b)
max_nodes: 64
