# Issue 5, data size: the scorer on 600 train tasks with trap pairs.
base: jobs/train_retriever.yaml
output_dir: runs/large/sweep
experiments:
  - name: text_only
    overrides: {memory_dir: runs/large, collect_dir: runs/large/collect_similar, model: {use_images: false}}
