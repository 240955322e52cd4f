# Issue 5: the scorer on data with trap pairs (collect_preferences_similar.yaml).
base: jobs/train_retriever.yaml
output_dir: runs/local/sweep_similar
experiments:
  - name: text_only
    overrides: {collect_dir: runs/local/collect_similar, model: {use_images: false}}
  - name: images
    overrides: {collect_dir: runs/local/collect_similar}
