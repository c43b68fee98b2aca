"""Generate a suite's expert demonstrations into the cache (resumable, parallel over tasks).

    python tools/make_demos.py --suite envs/fsail15.yaml [--workers 2] [--tasks PickCube ...]
"""

from topic_rl.data.generate import main

if __name__ == "__main__":
    raise SystemExit(main())
