# Issue 5, data size: the scorer on 1800 train tasks with trap pairs (3x runs/large).
base: configs/train_retriever.yaml
output_dir: runs/xl/sweep
experiments:
  - name: text_only
    overrides: {memory_dir: runs/xl, collect_dir: runs/xl/collect_similar, model: {use_images: false}}
