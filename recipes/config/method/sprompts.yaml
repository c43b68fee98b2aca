# S-Prompts: per-session prompts + head on the frozen base backbone; k-means keys pick them.
name: sprompts
options:
  num_prompts: 5
  keys_per_session: 5
  key_samples: 1024
