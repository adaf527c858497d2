"""Train an exploration policy (LITE-2D by default) with PPO on procedural floors.

  python train.py                                   # the CPU default: small floors, minutes
  python train.py --config configs/lite2d.yaml      # the paper's setting (L=240, M=480)
  python train.py train.policy=ans_global ppo.num_envs=32
  python train.py --resume runs/lite2d-...                # continue a killed run
  python train.py --config configs/lite2d.yaml train.init_from=lite_jax/bundles/lite2d   # fine-tune its weights

At the end the policy and the random-goal explorer run one episode on each of the same held-out
'val' floors, and the script says whether the policy covers more.
"""
import argparse
import os


def parser():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="YAML file with sections world, ppo, train (default: configs/default.yaml)")
    ap.add_argument("--run-dir", default=None, help="default: runs/<policy>-<time>")
    ap.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its last checkpoint")
    ap.add_argument("overrides", nargs="*", help="section.key=value")
    return ap


def main(argv=None):
    a = parser().parse_args(argv)
    a.config = a.config or os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", "default.yaml")
    from lite_jax import training   # after parsing: --help and argument errors answer before jax loads
    return training.run(a)


if __name__ == "__main__":
    main()
