# Issue 2's measurement: explorer SR/steps with no, same-scene and misleading references.
memory_dir: runs/local
split: test
repeats: 5
episode:
  horizon_per_subtask: 40
explorer:
  epsilon: 0.05
  frontier_noise: 3.0
  anchor_weight: 8.0
