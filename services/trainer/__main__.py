from services.trainer.node import main

main()
