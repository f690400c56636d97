"""One episode of the merge ramp with a scripted merge policy: prints the objectives and the cost.

    python recipes/demo_env.py --density high --seed 0
"""
import argparse

import torch
from tensordict import TensorDict

from dsmop_torchrl.envs import make_merge_env

LANE_LEFT, IDLE = 0, 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--density", default="high", help="low | medium | high")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    env = make_merge_env(args.density, seed=args.seed)
    td = env.reset()
    print(f"density rho = {float(td['density']):.3f}; step: [r_eff, r_flow, r_comf]  cost  utility")
    n_actions = env.action_spec.shape[-1]
    merged = False
    while True:
        # merge left once on the acceleration lane, then keep the lane
        ego = env.base_env._env.unwrapped.vehicle
        action = LANE_LEFT if (ego.lane_index == ("b", "c", 2) and not merged) else IDLE
        merged |= action == LANE_LEFT
        td["action"] = torch.nn.functional.one_hot(torch.tensor(action), n_actions)
        td = env.step(td)
        nxt: TensorDict = td["next"]
        o = nxt["objectives"].tolist()
        print(f"{int(nxt['step_count']):3d}: [{o[0]:6.2f}, {o[1]:6.2f}, {o[2]:5.2f}]  {float(nxt['cost']):.1f}  {float(nxt['reward']):.3f}")
        if nxt["done"].item():
            break
        td = env.step_mdp(td)
    print(f"success={bool(nxt['is_success'])} crashed={bool(nxt['crashed'])} "
          f"episode cost={float(nxt['episode_cost']):.2f} objectives sum={[round(v, 1) for v in nxt['episode_objectives'].tolist()]}")


if __name__ == "__main__":
    main()
