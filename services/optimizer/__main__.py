from services.optimizer.node import main

main()
