"""o2a_jax.convert: weights between torch-layout files and One2Any Flax variables.

formats       read/write `.safetensors`, `.npz`, `.ckpt`/`.pth` (torch extra), containers
sd_layouts    Stable-Diffusion key tables: CompVis/ldm and diffusers <-> One2Any torch keys
keys          One2Any torch keys <-> Flax variable paths (rules)
torch_layout  One2Any torch-layout state dict <-> Flax variables (layout transforms, strict)
checkpoint    a converted model as an orbax checkpoint directory (variables + config JSON)
pipeline      end to end: official / SD-1.5 files -> variables (SD merged into a fresh model)
__main__      `python -m o2a_jax.convert --from {one2any,compvis,diffusers} ... | --to torch`
"""
