"""TensorDictModules of the policy: text encoder, tokenizers, transformer, prompts, heads."""
