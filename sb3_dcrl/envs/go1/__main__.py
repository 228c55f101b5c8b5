"""``python -m sb3_dcrl.envs.go1``: collect a Go1 dataset with the scripted trot (:func:`sb3_dcrl.envs.go1.datasets.main`)."""

from sb3_dcrl.envs.go1.datasets import main

if __name__ == "__main__":
    main()
