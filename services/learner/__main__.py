from disastervc.services.learner.cli import main

main()
