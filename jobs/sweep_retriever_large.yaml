# A sweep on the 600-task collection with trap pairs (build_memory_large.yaml, then
# collect_preferences_large_similar.yaml): how the scorer grows with data.
base: jobs/train_retriever.yaml
output_dir: runs/large/sweep
experiments:
  - name: text_only
    overrides: {memory_dir: runs/large, collect_dir: runs/large/collect_similar, model: {use_images: false}}
