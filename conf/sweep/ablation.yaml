# @package _global_
# The paper's ablation as one multirun: {LoRA, DoRA} x {ResNet, MHA-ResNet} x {fixed, predicted K}
# x 3 seeds on SCARED, the other axes as in dora_mha_predK:
#   python -m endosfm3d.train -m +sweep=ablation data.root=$SCARED_ROOT
defaults:
  - override /model/depth: da2_vits
  - override /model/flow: af
  - override /loss: af_sfmlearner
  - override /data: scared

task_name: ablation

hydra:
  sweeper:
    params:
      model/adapter: lora,dora
      model/pose: resnet,mha_resnet
      model/intrinsics: fixed,predicted
      seed: 0,1,2
  sweep:
    subdir: ${hydra:runtime.choices.model/adapter}_${hydra:runtime.choices.model/pose}_${model.intrinsics}K/seed=${seed}
