"""Packaging: the top-level folders runtime/, train/, export/ and synth/ install as subpackages of
``diffren`` (package-dir mapping), every subpackage found by discovery. Metadata is in pyproject.toml."""
from setuptools import find_packages, setup

TOP = ("runtime", "train", "export", "synth")

setup(
    packages=["diffren"] + [f"diffren.{t}" + (f".{p}" if p else "") for t in TOP for p in ["", *find_packages(t)]],
    package_dir={"diffren": "diffren", **{f"diffren.{t}": t for t in TOP}},
)
