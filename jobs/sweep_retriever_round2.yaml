# A sweep of fused object tokens: the compact text input of the scorer, against the default.
base: jobs/train_retriever.yaml
output_dir: runs/local/sweep2
experiments:
  - name: fused_text_only_32ep
    overrides: {model: {template: fused, use_images: false}, optim: {epochs: 32}}
  - name: fused_text_only_h128_32ep
    overrides: {model: {template: fused, use_images: false, local: {hidden: 128, intermediate: 256}}, optim: {epochs: 32}}
  - name: fused_images_16ep
    overrides: {model: {template: fused}}
