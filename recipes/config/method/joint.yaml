# Oracle reference: after session t, trains on all data of sessions 0..t (not continual).
name: joint
options: {}
