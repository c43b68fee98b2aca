"""Version of the on-disk demo format: bump it when the layout of stored demos changes."""

DEMO_FORMAT_VERSION = 1
