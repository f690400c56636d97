"""The README's picture: the privileged expert merging at high density on dsmop/MergeRamp-v1.

    python scripts/readme_gif.py docs/figures/merge_ramp_high.gif

Evaluation episode 3 of the high level (the protocol's seed), every second frame at 5 fps.
"""
import sys

if __name__ == "__main__":
    import gymnasium as gym
    from PIL import Image

    import dsmop_torchrl  # noqa: F401  (registers the env ids)
    from dsmop_torchrl.eval.expert import GapAcceptanceExpert
    from dsmop_torchrl.eval.protocol import DENSITY_LEVELS, eval_seed

    out = sys.argv[1] if len(sys.argv) > 1 else "merge_ramp_high.gif"
    env = gym.make("dsmop/MergeRamp-v1", render_mode="rgb_array", config={"density_range": list(DENSITY_LEVELS["high"])})
    policy = GapAcceptanceExpert()()
    obs, info = env.reset(seed=eval_seed("high", 3))
    policy.bind_env(env)
    frames = [env.render()]
    terminated = truncated = False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        frames.append(env.render())
    images = [Image.fromarray(f) for f in frames[::2]]
    images[0].save(out, save_all=True, append_images=images[1:], duration=200, loop=0, optimize=True)
    print(f"{out}: {len(frames)} steps, success={info['is_success']}")
