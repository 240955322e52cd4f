# Several trainings of the scorer on one collection, one override set each (input design and
# model size): mart sweep-retriever writes each under <output_dir>/<name> and sweep.md, the table.
base: jobs/train_retriever.yaml
output_dir: runs/local/sweep
experiments:
  - name: default
    overrides: {}
  - name: text_only
    overrides: {model: {use_images: false}}
  - name: text_only_h128_32ep
    overrides: {model: {use_images: false, local: {hidden: 128, intermediate: 256}}, optim: {epochs: 32}}
  - name: text_only_lr2e-3_32ep
    overrides: {model: {use_images: false}, optim: {epochs: 32, lr: 2.0e-3}}
  - name: full_finetune_text_only
    overrides: {model: {use_images: false, lora: {enabled: false}}, optim: {epochs: 32, lr: 1.0e-3}}
