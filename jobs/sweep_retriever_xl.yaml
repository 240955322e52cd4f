# The same scorer (text only, trap-pair data) on 105, 326 and about 1,000 train tasks (runs/local,
# runs/large, runs/xl: 200, 600 and 1,800 train tasks collected with stratified_similar
# references): the data-size curve.
base: jobs/train_retriever.yaml
output_dir: runs/xl/sweep_scaling
experiments:
  - name: tasks_200
    overrides: {memory_dir: runs/local, collect_dir: runs/local/collect_similar, model: {use_images: false}}
  - name: tasks_600
    overrides: {memory_dir: runs/large, collect_dir: runs/large/collect_similar, model: {use_images: false}}
  - name: tasks_1800
    overrides: {memory_dir: runs/xl, collect_dir: runs/xl/collect_similar, model: {use_images: false}}
