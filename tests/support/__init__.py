"""What the tests share, beside the fixtures in the ``conftest.py`` files: builders of
requests and rows, seeders, hostile PNGs, real servers on loopback, a headless browser.

Test modules import helpers from here, never from one another (``test_*`` modules) nor from
``benchmarks``; ``tests/test_package_boundaries.py`` checks both.
"""
