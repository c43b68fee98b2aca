# Reference: the base session's policy, never trained again (what learning nothing scores).
name: frozen
options: {}
