"""Tests of loctool.pipeline."""
