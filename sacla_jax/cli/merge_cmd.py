"""`sacla-jax merge`."""

from sacla_jax.rundir.merge import describe, merge_dirs


def cmd_merge(args) -> int:
    print(describe(merge_dirs(args.out, args.runs, overwrite=args.overwrite)))
    return 0
