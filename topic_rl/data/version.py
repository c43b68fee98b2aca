"""Version of the on-disk demo format: bump it when the layout or meaning of stored demos changes.

- 1: first layout.
- 2: done/terminated only on an episode's last step; demos longer than the episode limit dropped.
"""

DEMO_FORMAT_VERSION = 2
