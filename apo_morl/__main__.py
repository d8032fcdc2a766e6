from apo_morl.cli import main

main()
