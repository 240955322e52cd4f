# Stage 1's scene encoder, pretrained on a stream of generated coloured homes (seeds of its own:
# disjoint from every benchmark split). Trained once per config: the result lands in
# <cache_dir>/<config hash>/ and is reused (the default config's encoder ships with the package).
cache_dir: runs/scene_encoders
seed: 0
benchmark: {train_scenes: 32, test_scenes: 1, tasks_per_scene: 4, room_colours: true}
steps: 300
batch_scenes: 48
images: all
eval_memory_dir: null
export_dir: runs/local/scene_encoder  # collect-preferences and evaluate read it from here
