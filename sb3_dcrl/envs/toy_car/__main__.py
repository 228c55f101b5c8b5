"""``python -m sb3_dcrl.envs.toy_car {stats,picture,reference}`` (:func:`sb3_dcrl.envs.toy_car.datasets.main`)."""

from sb3_dcrl.envs.toy_car.datasets import main

if __name__ == "__main__":
    main()
