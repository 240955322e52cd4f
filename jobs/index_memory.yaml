# Stage 1's memory index (docs/experiments/memory_index_scale.md): embedded with Ray Data in 2 tasks at once, written to
# <memory_dir>/index/<split>/. Rerun after the memory changed: new trajectories are appended,
# deleted ones removed.
memory_dir: runs/local
scene_encoder: runs/local/scene_encoder
splits: [train, test]
workers: 2
worker_num_cpus: 1.0
batch_size: 16
index: {per_trajectory: 4, exact_below: 50000, factory: "IVF{nlist},SQ6", nprobe: 64, fanout: 2048}
ray: {num_cpus: 2}
