# Does a reference help the agent at all? Explorer SR and steps with no reference, a same-home
# reference and a misleading one (another home), on the test tasks of runs/local.
memory_dir: runs/local
split: test
repeats: 5
episode:
  horizon_per_subtask: 40
explorer:
  epsilon: 0.05
  frontier_noise: 3.0
  anchor_weight: 8.0
