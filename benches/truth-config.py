"""Writes a daemon config that deploys a simulated drive's true extrinsics
(before any `--change`), so that every alert on a drive without a change
is a false alarm. Shadow mode (the default), a private iceoryx2 prefix.

    python3 benches/truth-config.py DRIVE CONFIG STORE_DIR PREFIX
"""
import sys
import tomllib

drive, config, store, prefix = sys.argv[1:5]
with open(f"{drive}/ground_truth.toml", "rb") as f:
    truth = tomllib.load(f)["extrinsic"]
keys = ("x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg")
with open(config, "w") as f:
    f.write(f'[daemon]\nstore_dir = "{store}"\n[ipc]\niceoryx_prefix = "{prefix}"\n')
    # The recording's order: its first sensor is the reference.
    for name, e in truth.items():
        f.write(f'[[sensors]]\nname = "{name}"\nextrinsic = {{ ' + ", ".join(f"{k} = {e[k]}" for k in keys) + " }\n")
