"""Every numeric flag of the four algorithm scripts is checked: an out-of-range value ends `main()` with one
`error:` line before anything is built (no run starts, no traceback from inside torch or gymnasium). One table of
out-of-range values, keyed by flag, so a flag the scripts share is refused by the same rule in each; a new numeric
flag fails `test_every_numeric_flag_has_an_out_of_range_value` until it gets an entry here and a check there."""

import dataclasses
import importlib
import subprocess
import typing

import pytest
from conftest import PY, ROOT

SCRIPTS = ("ppo_plus_continuous", "ppo_continuous", "trpo_continuous", "sac_continuous")

# one value outside each flag's range (the same value wherever scripts share the flag)
OUT_OF_RANGE = {
    "seed": "-1",  # gymnasium's reset(seed=) and NumPy's seeding take non-negative seeds only
    "threads": "0",
    "checkpoint_every": "-5",
    "total_timesteps": "0",
    "learning_rate": "0",
    "num_envs": "0",
    "num_steps": "0",
    "gamma": "1.5",
    "gae_lambda": "1.5",
    "minibatch_size": "0",
    "num_minibatches": "0",
    "update_epochs": "0",
    "min_critic_minibatches": "-1",
    "clip_coef": "-1",
    "ent_coef": "-1",
    "vf_coef": "-1",
    "max_grad_norm": "0",
    "target_kl": "0",
    "buffer_size": "0",
    "num_critics": "0",
    "num_action_samples": "0",
    "hidden_size": "0",
    "alpha": "-1",
    "target_entropy_scale": "inf",
    "alpha_min": "0",
    "eval_every": "0",
    "eval_episodes": "0",
    "cg_damping": "-1",
    "cg_iters": "0",
    "line_search_steps": "0",
    "line_search_shrink": "1.5",
    "adam_eps": "0",
    "vf_epochs": "0",
    "log_std_init": "inf",
    "clip_obs": "0",
    "clip_reward": "0",
    "tau": "0",
    "batch_size": "0",
    "learning_starts": "-1",
    "policy_lr": "0",
    "q_lr": "0",
    "policy_frequency": "0",
    "target_network_frequency": "0",
    "log_every": "0",
}


def numeric_flags(module) -> list:
    """The Args fields typed int or float (Optional included)."""
    hints = typing.get_type_hints(module.Args)
    flags = []
    for field in dataclasses.fields(module.Args):
        types = [t for t in (typing.get_args(hints[field.name]) or (hints[field.name],)) if t is not type(None)]
        if types and types[0] in (int, float):
            flags.append(field.name)
    return flags


CASES = [(s, f) for s in SCRIPTS for f in numeric_flags(importlib.import_module(s))]


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_numeric_flag_has_an_out_of_range_value(script):
    """The table above covers every numeric flag, so the parametrized test below tries each one."""
    missing = [f for f in numeric_flags(importlib.import_module(script)) if f not in OUT_OF_RANGE]
    assert not missing, f"{script}: give these flags an out-of-range value in OUT_OF_RANGE: {missing}"


@pytest.mark.parametrize("script,flag", CASES, ids=[f"{s.split('_continuous')[0]}--{f}" for s, f in CASES])
def test_out_of_range_flag_refused_with_one_error_line(script, flag, monkeypatch, capsys):
    """main() refuses the value with SystemExit('error: ...'), one line, before an env or a network is built."""
    module = importlib.import_module(script)

    def built(*_, **__):
        raise AssertionError(f"{script} --{flag.replace('_', '-')} {OUT_OF_RANGE[flag]} started a run")

    for name in ("train", "make_env", "make_vector_env", "build"):
        monkeypatch.setattr(module, name, built)
    with pytest.raises(SystemExit) as exit_info:
        module.main([f"--{flag.replace('_', '-')}", OUT_OF_RANGE[flag]])
    message = exit_info.value.code
    assert isinstance(message, str) and message.startswith("error: ") and "\n" not in message, message
    assert flag.replace("_", "-") in message, f"the error does not name --{flag.replace('_', '-')}: {message}"
    assert "Traceback" not in capsys.readouterr().err


CLI_FLAG = {"ppo_plus_continuous": "--clip-coef", "ppo_continuous": "--clip-coef", "trpo_continuous": "--target-kl"}
CLI_FLAG["sac_continuous"] = "--tau"


@pytest.mark.parametrize("script", SCRIPTS)
def test_out_of_range_flag_on_the_command_line(script):
    """From the shell as a user types it: exit status 1, stderr exactly one line, `error: ...`."""
    out = subprocess.run(
        [PY, f"{script}.py", CLI_FLAG[script], "-1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1, out.stderr
    assert out.stderr.strip().splitlines() == [out.stderr.strip()] and out.stderr.startswith("error: "), out.stderr
