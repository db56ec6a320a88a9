from disastervc.services.actor.cli import main

main()
