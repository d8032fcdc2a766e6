"""APO-MORL: the `apo-morl` command line that groups every package's commands."""
