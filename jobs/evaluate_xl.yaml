# Every method with a scorer trained on the 1,800-task trap-pair collection (runs/xl: build_memory_xl,
# collect_preferences_xl_similar, train_retriever); runs/xl's test split is the default benchmark's.
memory_dir: runs/xl
scorer_dir: runs/xl/sweep_scaling/tasks_1800/scorer
output_dir: runs/xl/evaluation
repeats: 5
top_k: 8
probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
