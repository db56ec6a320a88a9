from disastervc.services.coordinator.cli import main

main()
