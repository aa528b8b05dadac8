"""Shared pytest options: ``--soak`` runs the large property / fuzz sizes (marked ``soak``)."""

from __future__ import annotations

import pytest


def pytest_addoption(parser):
    parser.addoption("--soak", action="store_true", default=False,
                     help="run soak-size property, fuzz and scaling tests (slow)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--soak"):
        return
    skip = pytest.mark.skip(reason="soak size: run with --soak")
    for item in items:
        if "soak" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def soak(request) -> bool:
    return bool(request.config.getoption("--soak"))
