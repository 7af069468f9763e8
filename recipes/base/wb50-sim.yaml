# Settings every backbone's wb50-sim recipe starts from (recipes/<backbone>/wb50-sim/hvd.yaml: base: ../../base/wb50-sim.yaml).
# CPU scale on the simulated WB-50.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
dataset: wb50-sim
method: hvd
hierarchy: r1_21dof
tasks: [0]
critic_preset: cpu
critic_steps: 2000
critic_batch_size: 64
critic_chunk_size: 16
critic_lr: 0.0003
policy_lr: 0.001
