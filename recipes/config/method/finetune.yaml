# The plain transformer policy, fine-tuned on each new session (the paper's baseline).
name: finetune
options: {}
