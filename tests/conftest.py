"""Shared test fixtures. Everything runs on CPU with tiny data the project makes itself."""

from __future__ import annotations

import os

# Two cores are shared by the whole suite: keep every library single-threaded in tests.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--device", action="store", default="cpu", help="torch device for model tests")


@pytest.fixture
def device(request) -> str:
    return request.config.getoption("--device")
