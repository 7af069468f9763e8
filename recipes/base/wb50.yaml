# Settings every backbone's wb50 recipe starts from (recipes/<backbone>/wb50/hvd.yaml: base: ../../base/wb50.yaml).
# Full scale: the paper's critic settings (Table 10); each backbone's hvd.yaml names its own policy table.
# Single-task: task 0 of the dataset; pick another with --set tasks=[2] (or a prompt).
dataset: wb50
method: hvd
hierarchy: r1_21dof
tasks: [0]
critic_preset: paper
critic_steps: 30000
critic_batch_size: 32
critic_chunk_size: 20
policy_batch_size: 32
