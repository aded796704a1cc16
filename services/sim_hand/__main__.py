from grasp_stabilizer.services.sim_hand.node import main

main()
