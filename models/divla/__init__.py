"""DiVLA itself (paper §3): configs and named sizes, the vision-language backbones (built-in ViT + LM,
Qwen2-VL), the diffusion action decoder with reasoning injection, the policy and its checkpoints."""
