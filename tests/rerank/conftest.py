"""Fixtures of the re-ranking tests."""

import pytest

from _rerank_tables import make_table


@pytest.fixture
def loc_table():
    return make_table
