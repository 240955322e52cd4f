# A sweep on the collection with trap pairs (collect_preferences_similar.yaml: same instruction,
# other home), the pairs a retriever must learn to rank low.
base: jobs/train_retriever.yaml
output_dir: runs/local/sweep_similar
experiments:
  - name: text_only
    overrides: {collect_dir: runs/local/collect_similar, model: {use_images: false}}
  - name: images
    overrides: {collect_dir: runs/local/collect_similar}
