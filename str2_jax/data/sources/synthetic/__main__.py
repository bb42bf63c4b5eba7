"""`python -m str2_jax.data.sources.synthetic`: the behaviour report."""

from str2_jax.data.sources.synthetic.report import main

main()
