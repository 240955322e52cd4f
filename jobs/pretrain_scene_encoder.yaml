# Stage 1's scene encoder, pretrained on a stream of generated coloured homes (seeds of their own:
# disjoint from every benchmark split). Trained once per config: the result lands in
# <cache_dir>/<config hash>/ and is reused (the default config's encoder ships with the package).
# regions 3: each 56-px view gives 9 local descriptors (docs/experiments/stage1_levers.md).
cache_dir: runs/scene_encoders
seed: 0
benchmark: {train_scenes: 32, test_scenes: 1, tasks_per_scene: 4, room_colours: true}
steps: 600
batch_scenes: 48
images: all
regions: 3
eval_every: 200
# the curves: the held-out homes and (with eval_memory_dir) a benchmark memory; eval_distractors:
# sizes of distractor trajectories (built once into <cache_dir>/distractors/) beside it at every
# point, final_distractors: at the last point only (2,000 cost about 4 min a point on 2 cores)
eval_memory_dir: null
eval_distractors: []
final_distractors: [2000]
export_dir: runs/local/scene_encoder  # collect-preferences and evaluate read it from here
