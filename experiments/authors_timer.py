"""Steady-state training speed of the SACLA authors' code (CAV-Research-Lab/SACLA), for
experiments/side_by_side.py. Run it with the authors' own Python (their venv, see
docs/performance.md), never with sacla-jax's; it imports nothing of sacla-jax.

  AUTHORS_PYTHON experiments/authors_timer.py --authors-src SRC --env InvertedPendulum-v4 --steps 3600

It builds their training class (Lyap_SAC_IP for InvertedPendulum-v4, Lyap_SAC for a Fetch
env) the way their src/prob_lyap/main.py run() does with its click defaults and
`--log none`, then times model.learn() from the callback of env step `--warmup` to that of
the last step: each step between is one env step and one gradient step of batch 256
(sbx.SAC's defaults, asserted below), and the first compile lies before the window. The
checkpoint directory their CheckpointManager creates goes to a temporary directory. Their
output goes to stderr; stdout gets one line: `AUTHORS steps_per_s=<float> steps=<N> env=<id>`.
"""

import argparse
import contextlib
import shutil
import sys
import tempfile
import time
from copy import deepcopy
from pathlib import Path


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--authors-src", required=True, help="the authors' checkout (the folder with src/prob_lyap)")
    p.add_argument("--env", default="InvertedPendulum-v4", help="InvertedPendulum-v4 or FetchReach-v4")
    p.add_argument("--steps", type=int, default=3600, help="total env steps passed to model.learn()")
    p.add_argument("--warmup", type=int, default=600, help="env step at which the timed window starts")
    p.add_argument("--beta", type=float, default=0.5, help="main.py -b")
    p.add_argument("--seed", type=int, default=0, help="main.py -s")
    a = p.parse_args(argv)
    if not 100 < a.warmup < a.steps:
        p.error("need learning_starts (100) < --warmup < --steps")
    return a


def main(argv=None) -> int:
    a = parse(argv)
    sys.path.insert(0, str(Path(a.authors_src) / "src"))
    stdout = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):
        import gymnasium as gym
        import gymnasium_robotics
        from prob_lyap.lyap_SAC import Lyap_SAC
        from prob_lyap.lyap_SAC_invertedpendulum import Lyap_SAC_IP
        from prob_lyap.utils.type_aliases import LyapConf
        from prob_lyap.utils.utils import seed_modules
        from stable_baselines3.common.callbacks import BaseCallback

        if hasattr(gym, "register_envs"):
            gym.register_envs(gymnasium_robotics)
        ckpt_root = tempfile.mkdtemp(prefix="sacla-authors-")
        # main.py's click defaults: 16 hidden, 1 layer, lyap_lr 4e-7, wm_lr 3e-5, actor_lr 1e-4.
        conf = LyapConf(seed=a.seed, n_hidden=16, n_layers=1, lyap_lr=4e-7, wm_lr=0.00003, actor_lr=0.0001,
                        ckpt_every=20_000, total_timesteps=a.steps, env_id=a.env,
                        ckpt_dir=str(Path(ckpt_root) / a.env / "0"), beta=a.beta, debug=False, logging="none")
        env = gym.make(conf.env_id)
        _, _, env = seed_modules(deepcopy(env), seed=conf.seed)
        cls = Lyap_SAC_IP if conf.env_id == "InvertedPendulum-v4" else Lyap_SAC
        model = cls(conf, "MultiInputPolicy", deepcopy(env), policy_kwargs=dict(net_arch=None), gamma=0.99,
                    qf_learning_rate=3e-4, verbose=0, tensorboard_log=None, device="auto")
        assert model.batch_size == 256 and model.learning_starts == 100 and model.gradient_steps == 1
        assert model.train_freq.frequency == 1 and model.train_freq.unit.value == "step"

        class Window(BaseCallback):
            times: dict = {}

            def _on_step(self):
                if self.model.num_timesteps in (a.warmup, a.steps):
                    self.times[self.model.num_timesteps] = time.perf_counter()
                return True

        window = Window()
        model.learn(total_timesteps=a.steps, log_interval=4, progress_bar=False, callback=window)
        shutil.rmtree(ckpt_root, ignore_errors=True)
        seconds = window.times[a.steps] - window.times[a.warmup]
    print(f"AUTHORS steps_per_s={(a.steps - a.warmup) / seconds:.3f} steps={a.steps} env={a.env}", file=stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
