from disastervc.services.replay.cli import main

main()
