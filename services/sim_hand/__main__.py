from services.sim_hand.node import main

main()
